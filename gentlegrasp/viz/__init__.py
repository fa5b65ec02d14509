"""Foxglove views of the bus: the 3D scene, fingertip images, control plots."""
