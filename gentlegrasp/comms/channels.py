"""The one channel table: every LCM channel of the system, its type, publisher, expected rate and group.

The logger, monitor, replay, staleness checks and docs/channels.md all read this table, so a
channel is named in exactly one place. `python -m gentlegrasp.comms.channels` prints the markdown table.

Groups: the channels travel in thirteen LCM multicast groups (same address, consecutive UDP ports; see
gentlegrasp.comms.bus.group_url). A socket receives every datagram of the groups it joined, wanted or not
(~14 us of CPU each here, tools/bench_bus.py), and the sender pays for each delivery. So each kind of
traffic has its own group and each process joins only the groups of what it reads: the 1 kHz hand loop
is three groups, one per channel (the driver reads HAND_COMMAND, the controller HAND_STATE, the
executive GRASP_STATE, and the slip-aware controller's GRASP_SLIP_STATE, which the executive does not
read, travels apart from it); the tactile frames, their shear fields, the arm and tracker channels and each
simulation truth channel travel apart, so that a sensor (on a LAN: its own computer) receives only the
main group's few events and, in simulation, SIM_CONTACT. ESTOP has its own group, so that an actuator
learns of it before anything else waiting. docs/channels.md has the table of groups and readers.
"""

from __future__ import annotations

from dataclasses import dataclass

import gentlegrasp_msgs as msgs

FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little")  # the hand's order, everywhere
N_FINGERS = len(FINGERS)


@dataclass(frozen=True)
class Channel:
    name: str
    type: type
    publisher: str
    rate_hz: float  # expected rate; 0 = on event
    logged: bool = True
    sim_only: bool = False  # ground truth: no control process may subscribe
    group: str = "main"  # LCM multicast group (GROUPS)

    @property
    def type_name(self) -> str:
        """Full LCM type name, package.type."""
        return f"gentlegrasp_msgs.{self.type.__name__}"


def tactile_channel(finger: str | int) -> str:
    """TACTILE_<FINGER> for a finger name or index (0 thumb .. 4 little)."""
    name = FINGERS[finger] if isinstance(finger, int) else finger
    if name not in FINGERS:
        raise ValueError(f"unknown finger {finger!r}; expected one of {', '.join(FINGERS)}")
    return f"TACTILE_{name.upper()}"


def preview_channel(finger: str | int) -> str:
    return tactile_channel(finger).replace("TACTILE_", "TACTILE_PREVIEW_")


def shear_channel(finger: str | int) -> str:
    """TACTILE_SHEAR_<FINGER>: the pins' displacement field of the finger's frames."""
    return tactile_channel(finger).replace("TACTILE_", "TACTILE_SHEAR_")


TACTILE_THUMB, TACTILE_INDEX, TACTILE_MIDDLE, TACTILE_RING, TACTILE_LITTLE = (
    tactile_channel(f) for f in FINGERS
)
TACTILE_CHANNELS: tuple[str, ...] = tuple(tactile_channel(f) for f in FINGERS)
SHEAR_CHANNELS: tuple[str, ...] = tuple(shear_channel(f) for f in FINGERS)
TACTILE_REREFERENCE = "TACTILE_REREFERENCE"
HAND_STATE = "HAND_STATE"
HAND_COMMAND = "HAND_COMMAND"
GRASP_STATE = "GRASP_STATE"
GRASP_SLIP_STATE = "GRASP_SLIP_STATE"
GRASP_REQUEST = "GRASP_REQUEST"
ARUCO_MARKERS = "ARUCO_MARKERS"
HANDOVER_TARGET = "HANDOVER_TARGET"
ARM_STATE = "ARM_STATE"
HANDOVER_STATUS = "HANDOVER_STATUS"
HEARTBEAT = "HEARTBEAT"
ESTOP = "ESTOP"
PROCESS_TABLE = "PROCESS_TABLE"
SIM_CONTACT = "SIM_CONTACT"
SIM_OBJECT = "SIM_OBJECT"
SIM_EVENT = "SIM_EVENT"
SIM_MARKERS = "SIM_MARKERS"
SIM_ARM = "SIM_ARM"

MAIN, HAND_STATE_GROUP, SAFETY = "main", "hand_state", "safety"
HAND_COMMAND_GROUP, GRASP_STATE_GROUP = "hand_command", "grasp_state"
TACTILE_GROUP, SHEAR_GROUP, HANDOVER_GROUP = "tactile", "tactile_shear", "handover"
SIM_CONTACT_GROUP, SIM_MARKERS_GROUP, SIM_ARM_GROUP, VIEWS_GROUP = "sim_contact", "sim_markers", "sim_arm", "views"
GRASP_SLIP_GROUP = "grasp_slip_state"
# The order is the UDP port offset (bus.group_url): main +0, hand_state +1, safety +2, hand_command +3,
# grasp_state +4, tactile +5, tactile_shear +6, handover +7, sim_contact +8, sim_markers +9, sim_arm +10,
# views +11, grasp_slip_state +12. New groups go at the end, so that the ports of the others stay where
# they are.
GROUPS: tuple[str, ...] = (MAIN, HAND_STATE_GROUP, SAFETY, HAND_COMMAND_GROUP, GRASP_STATE_GROUP, TACTILE_GROUP,
                           SHEAR_GROUP, HANDOVER_GROUP, SIM_CONTACT_GROUP, SIM_MARKERS_GROUP, SIM_ARM_GROUP,
                           VIEWS_GROUP, GRASP_SLIP_GROUP)
SERVE_ORDER: tuple[str, ...] = (SAFETY, HAND_STATE_GROUP, HAND_COMMAND_GROUP, GRASP_STATE_GROUP, TACTILE_GROUP,
                                SHEAR_GROUP, SIM_ARM_GROUP, SIM_CONTACT_GROUP, HANDOVER_GROUP, SIM_MARKERS_GROUP,
                                MAIN, GRASP_SLIP_GROUP, VIEWS_GROUP)  # first

_TABLE: list[Channel] = [
    *(Channel(tactile_channel(f), msgs.tactile_state_t, f"tactile_{f}", 30.0, group=TACTILE_GROUP) for f in FINGERS),
    *(Channel(preview_channel(f), msgs.tactile_preview_t, f"tactile_{f}", 2.0, group=VIEWS_GROUP) for f in FINGERS),
    *(Channel(shear_channel(f), msgs.tactile_shear_t, f"tactile_{f}", 30.0, group=SHEAR_GROUP) for f in FINGERS),
    Channel(TACTILE_REREFERENCE, msgs.tactile_rereference_t, "any (operator, executive)", 0),
    Channel(HAND_STATE, msgs.hand_state_t, "hand_driver", 1000.0, group=HAND_STATE_GROUP),
    Channel(HAND_COMMAND, msgs.hand_command_t, "grasp_controller", 1000.0, group=HAND_COMMAND_GROUP),
    Channel(GRASP_STATE, msgs.grasp_state_t, "grasp_controller", 1000.0, group=GRASP_STATE_GROUP),
    Channel(GRASP_SLIP_STATE, msgs.grasp_slip_state_t, "grasp_controller (--controller slip)", 1000.0,
            group=GRASP_SLIP_GROUP),
    Channel(GRASP_REQUEST, msgs.grasp_request_t, "executive (or operator)", 0),
    Channel(ARUCO_MARKERS, msgs.aruco_markers_t, "aruco_tracker", 30.0, group=HANDOVER_GROUP),
    Channel(HANDOVER_TARGET, msgs.handover_target_t, "aruco_tracker", 30.0, group=HANDOVER_GROUP),
    Channel(ARM_STATE, msgs.arm_state_t, "executive", 100.0, group=HANDOVER_GROUP),
    Channel(HANDOVER_STATUS, msgs.handover_status_t, "executive", 10.0),
    Channel(HEARTBEAT, msgs.heartbeat_t, "every process", 2.0),
    Channel(ESTOP, msgs.estop_t, "any (operator, supervisor)", 0, group=SAFETY),
    Channel(PROCESS_TABLE, msgs.process_table_t, "launch.py", 1.0),
    Channel(SIM_CONTACT, msgs.sim_contact_t, "sim_world", 100.0, sim_only=True, group=SIM_CONTACT_GROUP),
    Channel(SIM_OBJECT, msgs.sim_object_t, "sim_world", 50.0, sim_only=True, group=VIEWS_GROUP),
    Channel(SIM_EVENT, msgs.sim_event_t, "sim_world", 0, sim_only=True),
    Channel(SIM_MARKERS, msgs.sim_markers_t, "sim_world", 30.0, sim_only=True, group=SIM_MARKERS_GROUP),
    Channel(SIM_ARM, msgs.sim_arm_t, "ur_emulator (sim)", 125.0, sim_only=True, group=SIM_ARM_GROUP),
]

CHANNELS: dict[str, Channel] = {c.name: c for c in _TABLE}

# Every generated type by full name, and by packed fingerprint (to decode unknown channels).
TYPES_BY_NAME: dict[str, type] = {
    f"gentlegrasp_msgs.{n}": getattr(msgs, n) for n in dir(msgs) if n.endswith("_t")
}
TYPES_BY_FINGERPRINT: dict[bytes, type] = {t._get_packed_fingerprint(): t for t in TYPES_BY_NAME.values()}


def channel(name: str) -> Channel:
    try:
        return CHANNELS[name]
    except KeyError:
        raise KeyError(f"unknown channel {name!r}; see gentlegrasp/comms/channels.py") from None


def group_of(name: str) -> str:
    """The group a channel travels in; a channel not in the table travels in the main group."""
    c = CHANNELS.get(name)
    return c.group if c is not None else MAIN


def groups_for_pattern(pattern: str) -> tuple[str, ...]:
    """The groups a subscription to an LCM channel regex must join, in GROUPS order: those of the
    table's channels it matches, and the main group unless it names one table channel exactly (a
    channel outside the table travels in the main group)."""
    import re

    try:
        rx = re.compile(pattern)
    except re.error:
        return (MAIN,)
    found = {c.group for c in _TABLE if rx.fullmatch(c.name)}
    exact = re.sub(r"\\(.)", r"\1", pattern) in CHANNELS  # a plain name, or re.escape of one
    if not exact:
        found.add(MAIN)
    return tuple(g for g in GROUPS if g in found)


def type_for_data(data: bytes) -> type | None:
    """The generated type whose fingerprint starts this encoded message, or None."""
    return TYPES_BY_FINGERPRINT.get(bytes(data[:8]))


def markdown_table() -> str:
    rows = ["| channel | type | publisher | rate (Hz) | group | logged |", "|---|---|---|---|---|---|"]
    for c in _TABLE:
        rate = f"{c.rate_hz:g}" if c.rate_hz else "on event"
        note = " (ground truth; sim only)" if c.sim_only else ""
        rows.append(f"| `{c.name}` | `{c.type_name}` | {c.publisher}{note} | {rate} | {c.group} "
                    f"| {'yes' if c.logged else 'no'} |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(markdown_table())
