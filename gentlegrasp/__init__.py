"""gentlegrasp: tactile-driven gentle grasping and human-to-robot handover (Ford et al.)."""

__version__ = "0.1.0"
