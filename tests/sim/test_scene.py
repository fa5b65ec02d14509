"""The simulated scene: marker poses agree with the paper's equations and the operator's behaviour."""

from __future__ import annotations

import numpy as np
import pytest

from gentlegrasp.arm.ur5 import pose_to_matrix
from gentlegrasp.handover import geometry as hg
from gentlegrasp.sim import scene


def test_markers_reproduce_bd_exactly_and_match_the_checked_helpers() -> None:
    op = scene.Operator()
    op.palm = np.array([0.55, 0.10, 0.30])
    tcp = pose_to_matrix([0.42, -0.2, 0.33, 0.1, -0.05, 0.2])
    Ta, Tc = scene.markers_in_camera(tcp, op)
    cfg = op.cfg
    bd = hg.bd_to_base(hg.bd_vector(Ta, Tc, cfg.dy_ab, cfg.dz_ab, cfg.dz_cd), cfg.T_base_camera)
    np.testing.assert_allclose(bd, op.palm - tcp[:3, 3], atol=1e-12)
    ref_a = hg.camera_from_base(cfg.T_base_camera, hg.marker_for_point(
        tcp @ scene.pose_matrix(np.zeros(3), scene.R_FACING), (0.0, cfg.dy_ab, cfg.dz_ab)))
    ref_c = hg.camera_from_base(cfg.T_base_camera, hg.marker_for_point(
        scene.pose_matrix(op.palm, scene.R_FACING), (0.0, 0.0, cfg.dz_cd)))
    np.testing.assert_allclose(Ta, ref_a, atol=1e-12)
    np.testing.assert_allclose(Tc, ref_c, atol=1e-12)


def test_operator_reaches_places_once_hand_arrives_and_lets_go_when_grasp_holds() -> None:
    op = scene.Operator()
    away = np.array([0.4, -0.25, 0.35])
    for _ in range(3000):
        assert op.step(0.001, away, 0.0, False) == ""
    assert op.phase == scene.OFFERING
    np.testing.assert_allclose(op.palm, op.cfg.palm_handover)
    placed = [op.step(0.001, op.handover_stop, 0.0, False) for _ in range(400)]
    assert placed.count("place") == 1 and op.phase == scene.PLACED
    for _ in range(400):
        op.step(0.001, op.handover_stop, 0.0, False)
    assert op.phase == scene.PLACED  # does not let go while the grasp does not hold
    for _ in range(600):
        op.step(0.001, op.handover_stop, 0.0, True)
    assert op.phase == scene.RETRACTING


def test_operator_does_not_place_while_the_hand_moves() -> None:
    op = scene.Operator()
    for _ in range(3000):
        op.step(0.001, op.handover_stop, 0.05, False)
    assert op.phase == scene.OFFERING


def test_next_object_is_offered_once_per_handover_end_not_per_repeated_status() -> None:
    offer = scene.NextOffer(wait_s=1.95)
    offer.on_status(False, 0.0)
    assert not offer.due(10.0)  # nothing ended
    fired = []
    for k in range(70):  # the executive repeats DONE every 0.1 s from t = 1 until the next handover
        t = 1.0 + 0.1 * k
        offer.on_status(True, t)
        if offer.due(t):
            fired.append(t)
    assert fired == pytest.approx([3.0])  # once, 1.95 s after the end, not after each repeat
    offer.on_status(False, 9.0)  # the next handover runs
    offer.on_status(True, 20.0)  # and ends (ABORTED counts the same)
    assert not offer.due(21.0) and offer.due(22.0) and not offer.due(23.0)


def test_next_offer_disabled_with_no_wait() -> None:
    offer = scene.NextOffer(wait_s=0.0)
    offer.on_status(True, 0.0)
    assert not offer.due(1e6)
