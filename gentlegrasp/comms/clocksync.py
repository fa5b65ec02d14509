"""Another host's clock, judged from its messages alone: a bound on its offset, and the correction that
is safe to apply to its timestamps.

A message stamped `sent` on the sender's clock and received at `recv` on ours gives
recv - sent = delay - offset (offset: the sender's clock minus ours; delay >= 0). One-way messages cannot
tell a clock behind from a slow link, but a message that arrives before it was sent can only come from a
clock ahead, by at least that much. So over a window, offset >= max(sent - recv) =: `bound_us`, and
subtracting max(0, bound_us) from the sender's stamps moves them towards the truth and never past it:
a corrected stamp is never earlier than the true time, never later than the stamp itself, so ages
judged from corrected stamps err only towards "older" than the sender's own stamps would say; a
staleness check using them is never looser than one using the raw stamps. A clock behind (bound below
zero) is only reported: correcting it would hide a slow link.

Leads below `deadband_us` are left alone (synchronised hosts keep their own stamps, so a derived message
still carries its source's utime); a lead beyond `max_lead_us` is implausible: that message is refused and
not counted in the bound. The window's maximum follows a clock that steps forward at once and one that
steps back after `window_us` (meanwhile its stamps look older: the safe side). Pure: no I/O, no clock.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

AHEAD, BEHIND, BEYOND, SYNCED = "ahead", "behind", "beyond", "synced"


@dataclass(frozen=True)
class ClockConfig:
    window_s: float = 2.0  # the bound is the maximum lead over this long (60 frames at 30 Hz)
    # A message further ahead than this is refused: a clock off by more than a tactile frame's whole
    # staleness budget (the controller's tactile_stale_s, 0.1 s) is not kept, it is unsynchronised.
    max_lead_s: float = 0.1
    deadband_s: float = 0.001  # leads below this are not corrected (synchronised hosts: chrony keeps < 1 ms)
    behind_warn_s: float = 0.020  # messages this late at best are reported (clock behind, or a slow link)

    def validate(self) -> ClockConfig:
        if not self.window_s > 0:
            raise ValueError(f"clock window must be > 0 s, got {self.window_s}")
        if not 0 <= self.deadband_s <= self.max_lead_s:
            raise ValueError(f"clock deadband {self.deadband_s} s must be within 0..max lead {self.max_lead_s} s")
        if not self.behind_warn_s >= 0:
            raise ValueError(f"clock behind warning must be >= 0 s, got {self.behind_warn_s}")
        return self


class SenderClock:
    """One sender's clock as seen from its messages: observe() each message, correct() its stamps."""

    def __init__(self, cfg: ClockConfig | None = None) -> None:
        self.cfg = (cfg or ClockConfig()).validate()
        self._window_us = int(self.cfg.window_s * 1e6)
        self._max_lead_us = int(self.cfg.max_lead_s * 1e6)
        self._deadband_us = int(self.cfg.deadband_s * 1e6)
        self._leads: deque[tuple[int, int]] = deque()  # (recv, sent - recv), leads decreasing: a sliding maximum
        self.samples = 0
        self.refused = 0
        self.refused_lead_us = 0  # how far ahead the last refused message was
        self._last_good = self._last_refused = 0  # recv of the last taken / refused message

    def observe(self, sent: int, recv: int) -> bool:
        """Take one message (sent: its send stamp on the sender's clock; recv: our clock at its arrival).
        False if its lead is implausible (beyond max_lead_s): the caller drops the message."""
        lead = sent - recv
        if lead > self._max_lead_us:
            self.refused += 1
            self.refused_lead_us = lead
            self._last_refused = recv
            return False
        self._last_good = recv
        q = self._leads
        while q and q[-1][1] <= lead:
            q.pop()
        q.append((recv, lead))
        while q[0][0] < recv - self._window_us:
            q.popleft()
        self.samples += 1
        return True

    @property
    def bound_us(self) -> int:
        """Lower bound of the sender's clock minus ours, µs, over the window (0 before any message)."""
        return self._leads[0][1] if self._leads else 0

    @property
    def correction_us(self) -> int:
        """What correct() subtracts: the bound when the sender is ahead by more than the deadband, else 0."""
        b = self.bound_us
        return b if b > self._deadband_us else 0

    def correct(self, utime: int) -> int:
        """A stamp of the sender's clock on ours (unchanged when 0: never received)."""
        return utime - self.correction_us if utime > 0 else utime

    @property
    def status(self) -> str:
        """SYNCED, AHEAD (corrected), BEHIND (at best behind_warn_s late: reported, not corrected), or BEYOND
        (its last message was refused as too far ahead, and no good one since)."""
        if self._last_refused > self._last_good or (self.refused and not self._leads):
            return BEYOND
        if self.correction_us:
            return AHEAD
        if self.bound_us < -self.cfg.behind_warn_s * 1e6:
            return BEHIND
        return SYNCED


_NOTES = {AHEAD: "ahead (corrected)", BEHIND: "behind or late", BEYOND: "too far ahead (refused)"}
FIX = "synchronise the clocks (docs/multihost.md)"


class ClockWatch:
    """The clocks of several senders (by name): their bounds as heartbeat counters (clock_<name>_us), a
    line to log when one changes status (at most one per sender per `log_every_s`), and a short note for
    the heartbeat's detail ("" while every clock agrees). A sender's status is reported once it has sent
    `settle` messages: the first few of a start-up, delayed by its load, would say "late" of any clock
    (its stamps are corrected from the first message on all the same)."""

    def __init__(self, names: tuple[str, ...] | list[str], cfg: ClockConfig | None = None,
                 log_every_s: float = 10.0, settle: int = 30) -> None:
        self.names = list(names)
        self.clocks = [SenderClock(cfg) for _ in self.names]
        self.log_every_s = log_every_s
        self.settle = settle
        self._status = [SYNCED] * len(self.names)
        self._logged = [-1e18] * len(self.names)

    def __getitem__(self, i: int) -> SenderClock:
        return self.clocks[i]

    def report(self, now_s: float, what: str = "{name}") -> tuple[dict[str, int], list[str], str]:
        """(counters, lines to log, note) at monotonic time now_s; `what` names a sender in the lines
        ({name}, {NAME}: its name, upper case)."""
        counters, lines, notes = {}, [], []
        for i, (name, clock) in enumerate(zip(self.names, self.clocks, strict=True)):
            status = clock.status if clock.samples >= self.settle or clock.refused else self._status[i]
            counters[f"clock_{name}_us"] = clock.bound_us
            if status in _NOTES:
                notes.append(f"{name} {_NOTES[status]}")
            if status != self._status[i] and now_s - self._logged[i] >= self.log_every_s:
                self._status[i], self._logged[i] = status, now_s
                lines.append(f"{what.format(name=name, NAME=name.upper())}: {describe(clock)}")
        return counters, lines, ("clocks: " + ", ".join(notes) if notes else "")


def describe(clock: SenderClock) -> str:
    """What a sender's clock status means, for the log."""
    ms = clock.bound_us * 1e-3
    if clock.status == AHEAD:
        return f"its host's clock is {ms:.1f} ms ahead of this one's (at least): its times are corrected by that; {FIX}"
    if clock.status == BEHIND:
        return (f"its messages arrive {-ms:.1f} ms after they were sent, at best: its host's clock is behind or the "
                f"link is slow (not corrected: they count as that old); {FIX}")
    if clock.status == BEYOND:
        return (f"its messages come from {clock.refused_lead_us * 1e-3:.0f} ms in the future, beyond the "
                f"{clock.cfg.max_lead_s:g} s taken for a clock offset: refused; {FIX}")
    return f"its host's clock agrees with this one's ({ms:+.1f} ms)"
