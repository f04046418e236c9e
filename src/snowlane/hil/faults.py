"""Fault injection on any key: drop, delay, duplicate, reorder or corrupt messages (seeded).

Spec: ``KEY:FAULT=VALUE[,FAULT=VALUE...]`` with KEY a short key name (``camera/image``,
``t265/odom``, ``cmd``, ...) and FAULT one of ``drop``/``duplicate``/``reorder``/``corrupt``
(probabilities in [0, 1]) or ``delay`` (seconds), or ``stop`` (sim time after which nothing is
sent on the key). Example: ``--fault cmd:drop=0.2,delay=0.05 --fault camera/image:corrupt=0.1``.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

FAULTS = ("drop", "delay", "duplicate", "reorder", "corrupt", "stop")


@dataclass(frozen=True)
class FaultSpec:
    key: str
    drop: float = 0.0
    delay: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0
    stop: float = float("inf")


def parse_fault(text: str) -> FaultSpec:
    if ":" not in text:
        raise ValueError(f"fault {text!r} must look like KEY:FAULT=VALUE[,...], e.g. cmd:drop=0.2")
    key, _, rest = text.partition(":")
    values = {}
    for part in rest.split(","):
        name, eq, val = part.partition("=")
        name = name.strip()
        if name not in FAULTS or not eq:
            raise ValueError(f"fault {text!r}: unknown or incomplete {part!r}; faults are {FAULTS}")
        try:
            v = float(val)
        except ValueError:
            raise ValueError(f"fault {text!r}: {name} needs a number, got {val!r}") from None
        if name in ("drop", "duplicate", "reorder", "corrupt") and not 0.0 <= v <= 1.0:
            raise ValueError(f"fault {text!r}: {name} is a probability in [0, 1], got {v}")
        if name in ("delay", "stop") and v < 0:
            raise ValueError(f"fault {text!r}: {name} must be >= 0, got {v}")
        values[name] = v
    return FaultSpec(key.strip(), **values)


class FaultyPublisher:
    """Wraps ``put(payload, attachment)`` of a Zenoh publisher with a :class:`FaultSpec`."""

    def __init__(self, publisher, spec: FaultSpec | None, seed: int):
        self.pub, self.spec = publisher, spec
        self.rng = np.random.default_rng(seed)
        self.held = None
        self.counts = {f: 0 for f in FAULTS}
        self.lock = threading.Condition()
        self.queue: deque[tuple[float, bytes, bytes]] = deque()
        self.sender: threading.Thread | None = None

    def put(self, payload: bytes, attachment: bytes, sim_time_s: float = 0.0) -> None:
        s = self.spec
        if s is None:
            self.pub.put(payload, attachment=attachment)
            return
        r = self.rng
        if sim_time_s >= s.stop:
            self.counts["stop"] += 1
            return
        if r.random() < s.drop:
            self.counts["drop"] += 1
            return
        if r.random() < s.corrupt:
            self.counts["corrupt"] += 1
            b = bytearray(payload)
            if r.random() < 0.5 and len(b) > 8:
                b = b[: int(r.integers(1, len(b)))]  # truncated
            else:
                for i in r.integers(0, len(b), size=max(1, len(b) // 50)):
                    b[i] ^= 0xFF
            payload = bytes(b)
        copies = 2 if r.random() < s.duplicate else 1
        if copies == 2:
            self.counts["duplicate"] += 1
        if self.held is None and r.random() < s.reorder:
            self.counts["reorder"] += 1
            self.held = (payload, attachment)  # sent after the next message
            return
        for _ in range(copies):
            self._send(payload, attachment)
        if self.held is not None:
            held, self.held = self.held, None
            self._send(*held)

    def _send(self, payload: bytes, attachment: bytes) -> None:
        if self.spec is not None and self.spec.delay > 0:
            self.counts["delay"] += 1
            self._delayed(payload, attachment)
        else:
            self.pub.put(payload, attachment=attachment)

    def _delayed(self, payload: bytes, attachment: bytes) -> None:
        """Send ``delay`` seconds from now, in the order sent, as a slow link delays a stream (a timer per message
        would let a burst, such as a period's T265 samples, overtake itself)."""
        with self.lock:
            self.queue.append((time.monotonic() + self.spec.delay, payload, attachment))
            if self.sender is None:
                self.sender = threading.Thread(target=self._send_delayed, daemon=True)
                self.sender.start()
            self.lock.notify()

    def _send_delayed(self) -> None:
        while True:
            with self.lock:
                while not self.queue:
                    self.lock.wait()
                due, payload, attachment = self.queue[0]
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            with self.lock:
                self.queue.popleft()
            try:
                self.pub.put(payload, attachment=attachment)
            except Exception:  # noqa: BLE001  (the session closed its publisher: nothing left to send to)
                return
