"""gentlegrasp.sim.experiment (batch trials of the paper's experiments) and tools/experiment.py (CSV, JSON,
figures, live scoring). The batch subset is a few objects, one trial each, with a short hold."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from gentlegrasp.comms import clock
from gentlegrasp.grasp.control import ControllerConfig
from gentlegrasp.sim import experiment as ex
from gentlegrasp.sim.objects import object_by_id
from gentlegrasp.sim.world import DEPOSITED, DROPPED, World
from tools import experiment as tool

ROOT = Path(__file__).resolve().parents[2]


FAST = ex.TrialConfig(hold_s=1.0)


# ------------------------------------------------------------------------------------ metrics ----
def test_settle_time_is_first_contact_to_the_last_entry_into_the_band():
    t = np.arange(0.0, 5.0, 0.001)
    mu = np.zeros_like(t)
    eps = (t >= 1.0).astype(float)
    mu[t >= 1.0] = 0.60  # overshoot
    mu[t >= 1.5] = 0.51  # in band (0.475..0.525)
    mu[(t >= 2.0) & (t < 2.2)] = 0.40  # leaves it once
    mu[t >= 2.2] = 0.50  # and stays
    cur = 100 + 50 * (t > 1.2)
    g = ex.grasp_metrics(t, mu, eps, cur, t_start=0.5, t_end=5.0)
    assert g.first_contact_s == pytest.approx(0.5)
    assert g.settle_time_s == pytest.approx(1.2, abs=1e-6)
    assert g.oscillation == 1
    assert g.overshoot_pct == pytest.approx(20.0)
    assert g.pmc_ma == 150
    assert g.in_band_at_end


def test_not_settled_when_the_window_ends_outside_the_band():
    t = np.arange(0.0, 3.0, 0.001)
    mu = np.where(t > 1.0, 0.5, 0.0)
    mu[t > 2.9] = 0.7
    g = ex.grasp_metrics(t, mu, (t > 1.0).astype(float), np.full_like(t, 80.0), 0.0, 3.0)
    assert math.isnan(g.settle_time_s) and not g.in_band_at_end


def test_no_contact_gives_no_settle_but_a_peak_current():
    t = np.linspace(0, 1, 100)
    g = ex.grasp_metrics(t, np.zeros(100), np.zeros(100), np.linspace(0, 60, 100), 0.0, 1.0)
    assert math.isnan(g.first_contact_s) and math.isnan(g.settle_time_s) and g.pmc_ma == 60


def test_handover_score_follows_the_paper():
    assert ex.score_handover(DEPOSITED, 0, True, True) == ("deposited", 1.0)
    assert ex.score_handover(DEPOSITED, 2, True, True) == ("deposited_after_slip", 0.5)
    assert ex.score_handover(DROPPED, 1, True, True) == ("dropped", 0.0)
    assert ex.score_handover(DROPPED, 0, False, True) == ("not_stabilised", 0.0)
    assert ex.score_handover(0, 0, False, False) == ("not_placed", 0.0)


def test_slips_after_the_release_do_not_count():
    evs = [(1.0, "slip", "slipping, margin -0.1 N"), (1.2, "slip", "stopped after 2.0 mm"),
           (5.0, "slip", "slipping, margin -1 N")]
    assert ex.slip_starts(evs, before_s=4.0) == 1
    assert ex.slip_starts(evs) == 2


def _flags(*times: float):
    from types import SimpleNamespace
    return [(t, 0, SimpleNamespace(slip=True)) for t in times]


def test_slip_detection_scores_events_unseen_slips_and_flags_with_no_slip():
    from gentlegrasp.sim.world import SlipEpisode

    period = 1 / 30
    episodes = [SlipEpisode(2.0, mm=5.0), SlipEpisode(4.0, mm=3.0), SlipEpisode(6.0, mm=0.5)]
    # a run from 1.8 s (incipient: before the 2.0 s onset), nothing at 4.0 s, a run at 8.0 s with no slip,
    # and one past the window
    log = _flags(1.8, 1.8 + period, 8.0, 8.0 + period, 8.0 + 2 * period, 11.0)
    on_object = lambda t: t < 3.0  # noqa: E731  (the tips lose the object before the second slip)
    d = ex.score_slip_detection(log, episodes, (1.0, 10.0), [(7.5, 9.0)], tip_on_object=on_object)
    assert (d.events, d.detected, d.unseen, d.seen_detected) == (2, 1, 1, 1)  # 6.0 s is under 1 mm
    assert d.latencies_s == [pytest.approx(-0.2)]
    assert (d.flag_runs, d.unconfirmed) == (2, 1)  # the 8.0 s run: no slip from 2 frames before to 0.3 s after
    assert d.false_alarms == 1 and d.steady_s == pytest.approx(1.5) and d.holding_s == pytest.approx(9.0)
    # a run that starts long before a slip and lasts into it is that slip's flag, not one without a slip
    d = ex.score_slip_detection(_flags(*(1.0 + k * period for k in range(30))), episodes[:1], (0.0, 10.0), [])
    assert (d.events, d.detected, d.flag_runs, d.unconfirmed) == (1, 1, 1, 0)
    # ... and one that ends before the slip's lead time is not
    d = ex.score_slip_detection(_flags(1.0, 1.0 + period), episodes[:1], (0.0, 10.0), [])
    assert (d.events, d.detected, d.flag_runs, d.unconfirmed) == (1, 0, 1, 1)


def test_flag_runs_join_flags_under_the_gap():
    assert ex.flag_runs([1.0, 1.1, 1.25, 2.0, 2.3]) == [(1.0, 1.25), (2.0, 2.0), (2.3, 2.3)]
    assert ex.flag_runs([]) == []


def test_live_world_seed_mapping():
    # procs/sim_world.py: World(spec, seed=args.seed * 1000 + trial), first trial = 1
    assert ex.world_seed(7) == 7001
    assert len({ex.trial_seed(1, o, k) for o in range(1, 44) for k in range(20)}) == 43 * 20


# ---------------------------------------------------------------------------------- the arm ----
def test_arm_follows_the_moveL_profile_to_rest():
    arm = ex.Arm((0.40, -0.25, 0.35, 0.0, 0.0, 0.0))
    arm.move(0.0, (0.25, -0.50, 0.30, math.pi, 0.0, 0.0), 0.25, 0.5)
    dur = arm.traj.duration
    peak = 0.0
    for t in np.arange(0.0, dur + 0.01, 0.001):
        arm.sample(float(t))
        peak = max(peak, float(np.linalg.norm(arm.speed[:3])))
    assert arm.done
    assert np.allclose(arm.pose[:3], (0.25, -0.50, 0.30), atol=1e-9)
    m = arm.motion()
    assert np.allclose(m.rotation @ [0, 0, 1], [0, 0, -1], atol=1e-9)  # palm down
    assert peak == pytest.approx(0.25, rel=1e-3)  # cruises at the executive's fast speed
    assert np.all(arm.speed == 0)


def test_arm_moveJ_reaches_the_pose_with_the_jacobian_speed():
    """The carry and home are joint moves (as on the UR): the batch arm runs them in joint space."""
    from gentlegrasp.arm import ur5

    arm = ex.Arm((0.40, -0.25, 0.35, 0.0, 0.0, 0.0))
    goal = (0.25, -0.50, 0.30, math.pi, 0.0, 0.0)
    q1 = ur5.ik(ur5.pose_to_matrix(goal), arm.q)
    arm.move_joints(0.0, q1, 0.8, 1.2)
    dur, prev, peak = arm.traj.duration, arm.position.copy(), 0.0
    for t in np.arange(0.001, dur + 0.01, 0.001):
        arm.sample(float(t))
        fd = np.linalg.norm(arm.position - prev) / 0.001  # the speed reported is the pose's rate of change
        assert abs(float(np.linalg.norm(arm.speed[:3])) - fd) < 0.01 + 0.02 * fd
        prev, peak = arm.position.copy(), max(peak, fd)
    assert arm.done and peak > 0.1
    assert np.allclose(arm.pose[:3], goal[:3], atol=1e-6)
    assert np.allclose(arm.motion().rotation @ [0, 0, 1], [0, 0, -1], atol=1e-6)  # palm down
    assert np.allclose(arm.q, q1)


# ---------------------------------------------------------------------------------- sensors ----
class _FC:
    def __init__(self, ind: float = 0.0) -> None:
        self.in_contact = ind > 0
        self.indentation_mm, self.contact_x, self.contact_y, self.shear_x, self.shear_y = ind, 0.0, 0.0, 0.0, 0.0


def test_sensors_read_the_calibrated_deformation_after_the_latency():
    cfg = ex.TactileConfig(latency_s=0.010)
    s = ex.FingerSensors(cfg, seed=5)
    assert all(0.0 <= p < 1 / 30 for p in s.next_t)  # staggered phases within one frame
    untouched = [_FC()] * 5
    for k in range(51):  # the rig polls every cycle (1 ms)
        s.poll(k * 0.001, untouched)
    assert all(0 < d < 0.02 for d in s.deformation)  # camera noise only (~0.004), well below contact
    first_utime = list(s.utimes)
    pressed = [_FC(2.3)] * 5  # the calibrated gentle-grasp indentation: Delta ~ 0.5
    t = 0.05
    captured_at: dict[int, float] = {}
    while t < 0.2:
        t += 0.001
        before = list(s.utimes)
        s.poll(t, pressed)
        for i in range(5):
            if s.utimes[i] != before[i] and i not in captured_at and s.deformation[i] > 0.3:
                captured_at[i] = (s.utimes[i] - ex.EPOCH_US) * 1e-6
                assert t - captured_at[i] == pytest.approx(0.010, abs=0.0011)  # arrives latency after capture
    assert sorted(captured_at) == [0, 1, 2, 3, 4]
    assert all(0.45 < d < 0.55 for d in s.deformation)
    assert all(u > f for u, f in zip(s.utimes, first_utime, strict=True))


def test_sensors_are_deterministic_per_seed():
    def run(seed):
        s = ex.FingerSensors(ex.TactileConfig(untouched_bank=2), seed)
        out = []
        for k in range(40):
            s.poll(k * 0.005, [_FC(1.0 + 0.01 * k)] * 5)
            out.append(tuple(s.deformation))
        return out

    assert run(3) == run(3)
    assert run(3) != run(4)


# ----------------------------------------------------------------------------- batch trials ----
@pytest.fixture(scope="module")
def exp1_apple():
    return ex.run_exp1(object_by_id(28), ex.trial_seed(1, 28, 0), 0, replace(FAST, trace_every=5))


def test_exp1_trial_settles_gently(exp1_apple):
    r = exp1_apple
    assert r.outcome == "stable" and r.score == 1.0
    assert 0.2 < r.settle_time_s < 4.0
    assert 30 < r.pmc_ma < 350  # the paper's gentle-grasp threshold
    assert abs(r.final_mu - 0.5) <= 0.025
    assert r.n_contacts >= 2 and len(r.contacts) == 5
    # the world placed it with the live mapping's seed
    w = World(object_by_id(28), seed=ex.world_seed(r.seed))
    w.place_in_hand()
    assert r.placement == w.events[-1].detail
    tr = r.trace
    assert set(ex.TRACE_FIELDS) <= set(tr) and np.all(np.diff(tr["t"]) > 0)
    assert np.nanmax(tr["current"]) == r.pmc_ma
    # the tips on the object (world truth) as a bit mask per cycle: at the end, the trial's own on_object
    assert "".join("1" if int(tr["on_object"][-1]) >> i & 1 else "0" for i in range(5)) == r.on_object
    assert tr["on_object"][0] == 0 and "11" in r.on_object  # nothing touched before the grasp


def test_exp1_is_deterministic():
    cfg = replace(FAST, hold_s=0.3)
    a = ex.run_exp1(object_by_id(13), 77, 0, cfg).row()
    b = ex.run_exp1(object_by_id(13), 77, 0, cfg).row()
    assert a == b


def test_exp1_reference_limit_is_the_hand_drivers():
    # A hand-driver hard limit below the grasp's current must hold the squeeze back (safety applied)
    lim = replace(FAST, hold_s=0.3, exp1_timeout_s=3.0,
                  hand_safety=replace(FAST.hand_safety, warn_current_ma=40.0, hard_current_ma=60.0))
    r = ex.run_exp1(object_by_id(13), 77, 0, lim)
    assert r.pmc_ma < 120  # without the limit this small object draws ~230 mA
    assert r.outcome != "stable"


def test_exp2_handover_of_a_light_object_deposits_it():
    r = ex.run_exp2(object_by_id(28), ex.trial_seed(1, 28, 0))
    assert (r.outcome, r.score) == ("deposited", 1.0)
    assert math.isfinite(r.settle_time_s) and r.pmc_ma < 350
    assert math.isfinite(r.pmc_carry_ma) and 0.4 < r.carry_mu_min <= r.carry_mu_max < 0.7
    assert r.placement.startswith("x=")


def test_exp2_grasp_that_never_settles_releases_and_returns_home():
    # The executive's timeout path: release, then a joint move home (its joints from the inverse kinematics
    # nearest the present ones, as the UR's controller solves them) to the end of the handover.
    cfg = ex.TrialConfig(controller=ControllerConfig(stable_hold_s=1000.0))
    r = ex.run_exp2(object_by_id(28), ex.trial_seed(1, 28, 0), cfg=cfg)
    assert r.score == 0.0 and r.exec_phase == "done", (r.exec_phase, r.exec_detail)


def test_exp2_heavy_object_slips_out_in_the_turn():
    # The paper's item 9: its weight, palm down, reads as over-deformation, the controller opens, it falls
    r = ex.run_exp2(object_by_id(9), ex.trial_seed(1, 9, 0))
    assert r.score == 0.0 and r.outcome == "dropped"
    assert r.slip_events >= 1 and r.exec_phase == "carry"
    assert r.carry_mu_max > 0.525  # mu rose above the band during the turn


def test_weightless_heavy_object_succeeds():
    # The mechanism, not a script: the same trial without the mass is deposited
    spec = replace(object_by_id(9), mass_g=1.0)
    r = ex.run_exp2(spec, ex.trial_seed(1, 9, 0))
    assert r.score == 1.0


# -------------------------------------------------------------------------------- the tool ----
@pytest.fixture(scope="module")
def exp1_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp1")
    rc = tool.main(["exp1", "--objects", "13,20", "--trials", "1", "--out", str(out), "--hold-s", "0.5"])
    assert rc == 0
    return out


def test_tool_writes_a_well_formed_csv(exp1_run):
    rows = list(csv.DictReader(open(exp1_run / "trials.csv")))
    assert [int(r["object"]) for r in rows] == [13, 20]
    for r in rows:
        assert set(tool.CSV_FIELDS) == set(r)
        assert r["experiment"] == "exp1" and r["mode"] == "batch"
        assert r["category"] in ("household", "soft")
        float(r["settle_time_s"]), float(r["pmc_ma"]), int(r["oscillation"]), int(r["slip_events"])
        assert len(r["contacts"]) == 5 and set(r["contacts"]) <= {"0", "1"}
        assert int(r["seed"]) == ex.trial_seed(1, int(r["object"]), 0)


def test_tool_writes_a_summary(exp1_run):
    s = json.loads((exp1_run / "summary.json").read_text())
    assert s["experiment"] == "exp1" and s["trials"] == 2 and s["objects"] == 2
    rows = list(csv.DictReader(open(exp1_run / "trials.csv")))
    assert s["pmc_ma"]["max"] == max(float(r["pmc_ma"]) for r in rows)
    assert set(s["per_object"]) == {"13", "20"}
    assert s["machine"]["nproc"] >= 1 and s["wall_s"] > 0


def test_summary_measures_the_settle_also_from_the_grasp_request(exp1_run):
    s = json.loads((exp1_run / "summary.json").read_text())
    rows = list(csv.DictReader(open(exp1_run / "trials.csv")))
    from_request = sorted(float(r["first_contact_s"]) + float(r["settle_time_s"]) for r in rows)
    assert s["settle_from_request_s"]["n"] == 2
    assert s["settle_from_request_s"]["median"] == pytest.approx(sum(from_request) / 2)
    assert s["approach_s"]["max"] == max(float(r["first_contact_s"]) for r in rows)
    within = sum(1.0 <= x <= 3.0 for x in from_request) / 2
    assert s["settle_from_request_s"]["frac_within_1_3_s"] == within
    table = tool.compare_table("exp1", {"paper": s, "slip": s})
    row = f"{s['settle_from_request_s']['median']:.2f} s, {100 * within:.1f} %"
    assert f"| from the GRASP request: median, in 1–3 s |  | {row} | {row} |" in table.replace("|   ", "| ")


def test_summary_again_from_a_trials_csv(exp1_run, capsys):
    assert tool.main(["exp1", "--summary", "--out", str(exp1_run / "trials.csv")]) == 0
    text = capsys.readouterr().out
    s = json.loads((exp1_run / "summary.json").read_text())
    assert f"settle time from first contact: median {s['settle_time_s']['median']:.2f} s" in text
    assert f"from the GRASP request (approach median {s['approach_s']['median']:.2f} s" in text
    assert tool.main(["exp1", "--summary", "--out", str(exp1_run)]) == 0
    assert capsys.readouterr().out == text
    with pytest.raises(SystemExit):
        tool.main(["exp2", "--summary", "--out", str(exp1_run)])  # no exp2 trials there
    assert "no exp2 trials" in capsys.readouterr().err


def test_trace_trial_reports_the_batch_trial(exp1_run, capsys, tmp_path):
    from tools import trace_trial

    row = next(r for r in csv.DictReader(open(exp1_run / "trials.csv")) if r["object"] == "13")
    assert trace_trial.main(["exp1", "--object", "13", "--trial", "0", "--hold-s", "0.5",
                             "--csv", str(tmp_path / "t.csv")]) == 0
    text = capsys.readouterr().out
    # the same trial as the tool's (its seed, its outcome, its peak current) and every cycle in the CSV
    assert f"seed {row['seed']}" in text and f"outcome {row['outcome']}" in text
    assert f"PMC {float(row['pmc_ma']):.0f} mA in the grasp" in text
    lines = list(csv.DictReader(open(tmp_path / "t.csv")))
    assert max(float(x["current"]) for x in lines) == float(row["pmc_ma"])
    assert {x["phase_name"] for x in lines} == {"placed", "grasp"}


def test_trace_trial_phase_spans():
    from tools.trace_trial import phase_spans

    names = np.array(["a", "a", "b", "a"], dtype=object)
    assert phase_spans(names) == [("a", 0, 2), ("b", 2, 3), ("a", 3, 4)]


def test_tool_writes_the_figures(exp1_run):
    for name in ("exp1_responses.png", "exp1_pmc.png", "exp1_settle.png"):
        p = exp1_run / name
        assert p.stat().st_size > 5000 and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (exp1_run / "traces.npz").exists()


def _labelled(fig) -> None:
    """Every axis with data has an x label (or shares x with one that has) and a y label in its row."""
    axes = [a for a in fig.axes if a.has_data()]
    for a in axes:
        xs = a.get_shared_x_axes().get_siblings(a)
        assert any(b.get_xlabel() for b in xs), f"no x label for {a.get_title()!r}"
        row = a.get_subplotspec().rowspan
        same_row = [b for b in fig.axes if b.get_subplotspec().rowspan == row]
        assert a.get_ylabel() or any(b.get_ylabel() for b in same_row[:1]), f"no y label for {a.get_title()!r}"


def test_figures_have_labelled_axes_with_units(exp1_apple):
    import matplotlib.pyplot as plt

    rs = [exp1_apple, replace(exp1_apple, object=13, category="household", pmc_ma=220.0, settle_time_s=0.8)]
    fig = tool.fig_pmc(rs, "t")
    ax_bar, ax_box = fig.axes
    assert ax_bar.get_xlabel() == "object ID" and "(mA)" in ax_bar.get_ylabel()
    assert ax_box.get_xlabel() == "category" and "(mA)" in ax_box.get_ylabel()
    _labelled(fig)
    plt.close(fig)
    fig = tool.fig_responses([exp1_apple], "t")
    labels = [a.get_ylabel() for a in fig.axes]
    assert any("Δ" in y for y in labels) and any("(ticks)" in y for y in labels) and any("(mA)" in y for y in labels)
    assert fig.axes[-1].get_xlabel() == "time from GRASP request (s)"
    _labelled(fig)
    plt.close(fig)
    two = [replace(exp1_apple, experiment="exp2", score=1.0),
           replace(exp1_apple, experiment="exp2", trial=1, score=0.5)]
    fig = tool.fig_scores(two, "t")
    assert fig.axes[0].get_xlabel() == "object ID" and "out of 2" in fig.axes[0].get_ylabel()
    bars = [p.get_height() for p in fig.axes[0].patches]
    assert sorted(bars) == [0.5, 1.0]  # one full success and one partial (0.5) stacked on it
    plt.close(fig)
    fig = tool.fig_settle(rs, "t")
    assert "(s)" in fig.axes[0].get_ylabel()
    plt.close(fig)


def test_set_changes_the_model_and_the_controller_of_every_trial(tmp_path):
    """--set runs a sensitivity study: the same trials with one parameter changed. Softer elastic links
    need more motor travel for the same squeeze; a lower integral gain makes the PI slower. Both show in
    the settle time, and the settings are written beside the results."""
    settle = {}
    for name, sets in (("base", []), ("links", ["--set", "plant.link_stiffness_n=12"]),
                       ("gain", ["--set", "controller.ki_mu=5000"])):
        out = tmp_path / name
        argv = ["exp1", "--objects", "2", "--trials", "1", "--model", "calibrated", "--hold-s", "0.5",
                "--no-figures", "--out", str(out), *sets]
        assert tool.main(argv) == 0
        row = next(csv.DictReader(open(out / "trials.csv")))
        settle[name] = float(row["settle_time_s"])
        summary = json.loads((out / "summary.json").read_text())
        assert summary["config"]["settings"] == sets[1:]
    assert settle["links"] > settle["base"] + 0.2 and settle["gain"] > settle["base"] + 0.5, settle


def test_bad_settings_are_clear_errors(capsys):
    for item, says in (("plant.nope=1", "SoftHandParams has no field 'nope'"),
                       ("hand.x=1", "part one of plant, world, sensor"),
                       ("world.mindlin_shear=maybe", "'maybe' is not a bool"),
                       ("controller.ki_mu=abc", "'abc' is not a number"),
                       ("controller.kp_mu=-1", "kp_mu must be a positive number"),
                       ("novalue", "expected PART.FIELD=VALUE")):
        with pytest.raises(SystemExit):
            tool.main(["exp1", "--objects", "2", "--out", "/nonexistent/never-written", "--set", item])
        assert says in capsys.readouterr().err


def test_model_settings_take_the_fields_type():
    from gentlegrasp.sim.model import CALIBRATED, with_settings

    m = with_settings(CALIBRATED, {"plant.link_stiffness_n": "12", "world.mindlin_shear": "false",
                                   "sensor.processing_s": 0.03})
    assert m.plant.link_stiffness_n == 12.0 and m.world.mindlin_shear is False
    assert m.sensor.processing_s == 0.03 and m.plant.tendon_friction == CALIBRATED.plant.tendon_friction
    assert m.name.startswith("calibrated[") and with_settings(CALIBRATED, {}) is CALIBRATED


def test_bad_object_list_is_a_clear_error():
    with pytest.raises(SystemExit, match="no object"):
        tool.parse_objects("1,99")
    assert [s.id for s in tool.parse_objects("3-5,9")] == [3, 4, 5, 9]


# ------------------------------------------------------------------------------------- live ----
def test_a_live_trial_runs_the_model_and_controller_asked_for(tmp_path, monkeypatch):
    """--mode live passes the model and the controller to launch.py, as batch uses them."""
    seen = []

    def fake_run(cmd, **_kw):
        seen.append(cmd)
        raise tool.subprocess.TimeoutExpired(cmd, 1.0)

    monkeypatch.setattr(tool.subprocess, "run", fake_run)
    with pytest.raises(RuntimeError, match="wrote no log"):
        tool.run_live_trial(object_by_id(20), 0, 7, "exp2", tmp_path, 1.0, [], "calibrated", "slip", "0.5")
    cmd = seen[0]
    sets = [cmd[i + 1] for i, a in enumerate(cmd) if a == "--set"]
    assert {"object=20", "seed=7", "model=calibrated", "controller=slip", "time_scale=0.5"} <= set(sets)
    for bad in (["--mode", "live", "--time-scale", "fast"], ["--time-scale", "0.5"]):  # batch has no clock
        with pytest.raises(SystemExit):
            tool.main(["exp2", "--objects", "20", "--trials", "1", "--out", str(tmp_path), *bad])
    with pytest.raises(SystemExit):  # the batch rig's knobs mean nothing to a live run
        tool.main(["exp2", "--mode", "live", "--objects", "20", "--trials", "1", "--out", str(tmp_path),
                   "--latency-ms", "30"])


@pytest.mark.system
@pytest.mark.slow
@pytest.mark.parametrize("controller", ["paper", "slip"])
def test_live_trial_agrees_with_batch(tmp_path, controller):
    try:
        prefix = tool.netns_prefix()
    except tool.LiveUnavailable as exc:
        pytest.skip(f"this machine cannot make a private network namespace for the live system: {exc}")
    spec = object_by_id(28)
    seed = ex.trial_seed(1, 28, 0)
    # The live system at half speed, unless the session's clock is slower still: what is compared is the
    # system's computation against the batch model's, not whether this machine keeps real time at that
    # moment (bench_system and the whole-system tests check the rates).
    scale = "0.5" if clock.scale == 1.0 else ""
    live = tool.run_live_trial(spec, 0, seed, "exp2", tmp_path, 300.0, prefix, "ideal", controller, scale)
    batch = ex.run_exp2(spec, seed, cfg=ex.TrialConfig(model="ideal", grasp=controller))
    assert live.controller == batch.controller == controller  # the live log shows which controller ran
    said = "".join(p.read_text() for p in tmp_path.glob("*.log"))
    assert not scale or "time: 0.5x real time" in said  # the run went on the clock asked for
    # docs/experiments.md: same placement and outcome, settle within 0.15 s, PMC within 10 mA (two batch
    # runs of one placement differ by <= 0.04 s and 1 mA); live_health says whether live kept its rates
    why = f"live {live.row()}\nbatch {batch.row()}\nlive system: {live.live_health}"
    assert live.placement == batch.placement, why  # same world seed: the same placement
    assert live.outcome == batch.outcome, why
    assert abs(live.settle_time_s - batch.settle_time_s) <= 0.15, why
    assert abs(live.pmc_ma - batch.pmc_ma) <= 10, why
