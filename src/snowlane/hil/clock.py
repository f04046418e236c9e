"""The twin's clocks, and the inbox the car's commands land in.

Zenoh's callback thread offers each command to the :class:`CommandInbox`; the twin's loop waits
on it through a clock:

* :class:`LockstepClock` steps as soon as the command answering the frame just sent arrived
  (or the car's watchdog stop), so a session is reproducible whatever the machine's speed or load:
  it waits as long as the car is alive (a slow car is not a dead car: its liveliness token says
  which) and steps without a command only once the car has been gone ``timeout_s`` of wall time
  (the failsafe then acts).
* :class:`RealtimeClock` steps at the end of each control period, wall-clock paced, with the
  newest command however early it came. A twin that fell behind the wall (a slow render or physics
  step, a loaded machine) does not catch up in a burst of frames the car could not answer: its clock
  slips by the lateness, and the summary counts the slips.
"""

from __future__ import annotations

import threading
import time

CLOCKS = ("lockstep", "realtime")


class CommandInbox:
    """The newest accepted command and the frame it answers; latency of each answer."""

    def __init__(self):
        self.cond = threading.Condition()
        self.cmd: tuple[float, float] | None = None
        """(servo, esc) of the newest accepted command."""
        self.ref = -2
        """Frame sequence number the newest command answers."""
        self.new = False
        self.is_stop = False
        """The newest command is the car's watchdog stop (it answers no frame)."""
        self.duplicates = 0
        """Copies of the command in hand (the car repeats its last one when a lock-step frame is resent or its
        answer is late): not a drop, nothing was lost or refused."""
        self.sent_wall: dict[int, int] = {}
        self.last_sent = -1
        """The newest frame sent: a command cannot answer a later one."""
        self.latency_ms: list[float] = []
        self.transport_ms: list[float] = []

    def sent(self, seq: int) -> int:
        """Remember when frame ``seq`` went out (wall ns, for the latency of its answer)."""
        with self.cond:
            wall = self.sent_wall[seq] = time.time_ns()
            self.last_sent = max(self.last_sent, seq)
            self.sent_wall.pop(seq - 300, None)
        return wall

    def offer(self, ref: int, compute_us: float, cmd: tuple[float, float], now_ns: int) -> str | None:
        """Accept a command answering frame ``ref`` (< 0: a stop); the drop reason if it is refused."""
        with self.cond:
            if ref > self.last_sent:
                return "unsent"  # answers a frame that never went out: forged, or from another session
            if 0 <= ref == self.ref and cmd == self.cmd:
                self.duplicates += 1
                return "duplicate"  # the car's repeat of the command in hand (lock-step: one lost is made good)
            if 0 <= ref <= self.ref:
                return "stale"  # an old, reordered command, or another one for the frame already answered
            if ref >= 0:
                self.ref = ref
                sent = self.sent_wall.get(ref)
                if sent is not None:
                    self.latency_ms.append((now_ns - sent) / 1e6)
                    self.transport_ms.append((now_ns - sent) / 1e6 - compute_us / 1e3)
            self.cmd = cmd
            self.is_stop = ref < 0
            self.new = True
            self.cond.notify_all()
        return None

    def take(self) -> tuple[float, float] | None:
        """The command that came since the last take (None: none came). Call with ``cond`` held."""
        cmd = self.cmd if self.new else None
        self.new = False
        return cmd


class LockstepClock:
    RESEND_S = 0.5
    """Wall seconds without the answer after which the frame is sent again (with the period's last T265 sample and
    the route's map): a message lost on the way costs time, not the run. A slow car gets duplicates it drops."""

    def __init__(self, timeout_s: float, car_alive=lambda: False, resend=None):
        self.timeout_s = timeout_s
        self.car_alive = car_alive
        """Whether the car's liveliness token is present (while it is, the clock waits for the answer)."""
        self.resend = resend
        """Sends the frame being waited on again (None: never)."""
        self.timeouts = 0
        """Frames stepped without their answer (the car was gone)."""
        self.resends = 0
        self.longest_wait_s = 0.0

    def wait(self, inbox: CommandInbox, seq: int, steps: int, dt: float) -> tuple[float, float] | None:
        start = last_sent = time.monotonic()
        gone_since = None
        answered = lambda: inbox.new and (inbox.ref >= seq or inbox.is_stop)  # noqa: E731
        while True:
            with inbox.cond:
                if inbox.cond.wait_for(answered, 0.05):
                    break
            now = time.monotonic()
            if self.car_alive():
                gone_since = None
            else:
                gone_since = gone_since or now
                if now - gone_since >= self.timeout_s:
                    self.timeouts += 1
                    break
            if self.resend is not None and now - last_sent >= self.RESEND_S:  # outside the inbox's lock
                last_sent = now
                self.resends += 1
                self.resend()
        self.longest_wait_s = max(self.longest_wait_s, time.monotonic() - start)
        with inbox.cond:
            return inbox.take()


class RealtimeClock:
    timeouts = 0  # a real-time twin never waits for an answer

    def __init__(self, start: float, slip: bool = True):
        self.start = start
        self.slip = slip
        """Whether a late period moves the clock's origin (True) or the twin catches up by stepping at once until it
        is on time again (False: the frames of the stall go out back to back, sim time runs ahead of the car)."""
        self.slips = 0
        """Periods that began after their deadline (by more than a millisecond)."""
        self.slipped_s = 0.0
        """Their lateness in all: how much later than the wall clock the session ended."""
        self.max_late_s = 0.0
        self.log: list[tuple[float, float]] = []
        """The first 50 slips: (sim time of the period, lateness in ms)."""

    def wait(self, inbox: CommandInbox, seq: int, steps: int, dt: float) -> tuple[float, float] | None:
        deadline = self.start + (steps + 1) * dt
        late = time.monotonic() - deadline
        if late > 1e-3:
            self.slips += 1
            self.slipped_s += late
            self.max_late_s = max(self.max_late_s, late)
            if len(self.log) < 50:
                self.log.append((round(steps * dt, 3), round(late * 1e3, 1)))
            if self.slip:
                self.start += late
                deadline += late
        with inbox.cond:
            while (left := deadline - time.monotonic()) > 0:
                inbox.cond.wait(left)
            return inbox.take()


def make_clock(name: str, lockstep_timeout_s: float, car_alive=lambda: False, resend=None):
    if name == "lockstep":
        return LockstepClock(lockstep_timeout_s, car_alive, resend)
    if name == "realtime":
        return RealtimeClock(time.monotonic())
    raise ValueError(f"clock must be one of {CLOCKS}, got {name!r}")
