#!/usr/bin/env python3
"""Replay check: re-run the grasp controller on the GRASP_STATE inputs of MCAP logs and compare.

    python tools/replay_check.py LOG.mcap [LOG2.mcap ...] [--tol 0] [--all] [controller flags]
    python tools/replay_check.py --node LOG.mcap       # the whole controller node, from the recorded inputs

--node drives the controller node (its input rules included: gentlegrasp.grasp.node_replay) with the
log's TACTILE_*, HAND_STATE, GRASP_REQUEST and ESTOP messages and compares its GRASP_STATE and
HAND_COMMAND with the recorded ones, byte for byte; it needs a log with those channels (the logger's).

Exit 0 when every compared cycle reproduces the recording exactly, 1 at a divergence (printed:
cycle, field, recorded, recomputed), 2 when nothing could be compared or the log cannot be read.

The controller settings must be those of the recording: pass the same flags as the process had
(e.g. --kp-mu 1500), or a log written by tools/make_fixtures.py carries them in its metadata
("grasp_controller_config", JSON), which is used unless flags are given.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gentlegrasp import ConfigError
from gentlegrasp.comms.channels import GRASP_SLIP_STATE, GRASP_STATE, HAND_COMMAND
from gentlegrasp.grasp.control import ControllerConfig, add_config_flags, config_from_args
from gentlegrasp.grasp.node_replay import INPUT_CHANNELS, NodeReplayResult, replay_controller_node
from gentlegrasp.grasp.replaycheck import ReplayResult, replay, replay_slip
from gentlegrasp.grasp.slip import SlipConfig, add_slip_flags, slip_config_from_args
from gentlegrasp.logs import iter_messages, read_metadata

META_CONFIG_KEY = "grasp_controller_config"
SLIP_META_KEY = "slip_controller_config"


def recorded_config(paths: list[str]) -> ControllerConfig | None:
    """The controller config a fixture recorded in its metadata, if any."""
    for p in paths:
        for _name, data in read_metadata(p):
            if META_CONFIG_KEY in data:
                return ControllerConfig().with_overrides(**json.loads(data[META_CONFIG_KEY]))
    return None


def recorded_slip_config(paths: list[str]) -> SlipConfig | None:
    for p in paths:
        for _name, data in read_metadata(p):
            if SLIP_META_KEY in data:
                return SlipConfig().with_overrides(**json.loads(data[SLIP_META_KEY]))
    return None


def check_files(paths: list[str], cfg: ControllerConfig | None = None, tol: float = 0.0,
                stop_at_first: bool = True, slip_cfg: SlipConfig | None = None) -> ReplayResult:
    """Replay the GRASP_STATE messages of these files (in log order); a recording of the slip-aware
    controller (GRASP_SLIP_STATE present) is replayed with it, both messages compared."""
    if cfg is None:
        cfg = recorded_config(paths)
    states, slip_states = [], []
    for m in iter_messages(paths, channels=[GRASP_STATE, GRASP_SLIP_STATE]):
        if m.msg is not None:
            (states if m.channel == GRASP_STATE else slip_states).append(m.msg)
    if slip_states:
        res = replay_slip(states, slip_states, cfg, slip_cfg or recorded_slip_config(paths), tol=tol,
                          stop_at_first=stop_at_first)
        res.notes.insert(0, "slip-aware controller (GRASP_SLIP_STATE): both messages compared")
        return res
    return replay(states, cfg, tol=tol, stop_at_first=stop_at_first)


def check_node(paths: list[str], cfg: ControllerConfig | None = None, request_wait_s: float = 0.5,
               stop_at_first: bool = True) -> NodeReplayResult:
    """Drive the controller node with the recorded inputs of these files and compare its outputs."""
    if cfg is None:
        cfg = recorded_config(paths)
    chans = [*INPUT_CHANNELS, GRASP_STATE, HAND_COMMAND]
    messages = ((m.channel, m.data, m.log_time_ns // 1000) for m in iter_messages(paths, channels=chans, decode=False))
    return replay_controller_node(messages, cfg, request_wait_s, stop_at_first)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("logs", nargs="+", help="MCAP file(s) of one recording")
    ap.add_argument("--tol", type=float, default=0.0, help="absolute tolerance on float outputs (0 = exact)")
    ap.add_argument("--all", action="store_true", help="go on past the first divergence")
    ap.add_argument("--node", action="store_true",
                    help="replay the whole controller node (its input rules) from the recorded input messages")
    ap.add_argument("--request-wait-s", type=float, default=0.5,
                    help="with --node: the controller's --request-wait-s in the recording")
    add_config_flags(ap)
    add_slip_flags(ap)
    args = ap.parse_args(argv)
    for p in args.logs:
        if not Path(p).is_file():
            print(f"replay_check: no such file: {p}", file=sys.stderr)
            return 2
    try:
        flags_given = any(getattr(args, k) is not None for k in vars(args) if k.startswith("cfg_"))
        cfg = config_from_args(args) if flags_given else None
        slip_given = any(getattr(args, k) is not None for k in vars(args) if k.startswith("slip_"))
        slip_cfg = slip_config_from_args(args) if slip_given else None
        if args.node:
            res = check_node(args.logs, cfg, args.request_wait_s, stop_at_first=not args.all)
        else:
            res = check_files(args.logs, cfg, args.tol, stop_at_first=not args.all, slip_cfg=slip_cfg)
    except (ConfigError, json.JSONDecodeError) as exc:
        print(f"replay_check: bad controller settings: {exc}", file=sys.stderr)
        return 2
    print(res.summary())
    if res.divergence is not None:
        return 1
    return 0 if res.ok else 2


if __name__ == "__main__":
    sys.exit(main())
