"""Real-time scheduling for Zenoh's threads, the link's half of the camera->command path.

On a shared machine the link's tail latency is mostly wake-up latency: a frame or a command
waits for Zenoh's receive thread to be scheduled. ``SCHED_FIFO`` for Zenoh's runtime threads
(in both nodes) lets them run the moment data arrives; our own threads (physics, rendering,
recording, perception, the policy) keep the normal scheduler. Measured here (`snowlane bench
hil`, 60 s, 224x224 frames at 30 Hz): link p99 2.03 ms without, 1.20-1.42 ms with. Putting the
car's frame thread on SCHED_FIFO too gave 1.36 ms on the link alone but slowed the policy's 30 ms
frames (p99 compute 41 -> 83 ms: on two cores it starved the twin and the T265 thread), so it is
not done. Even so, on two cores this costs the policy path ~1.5 ms of compute a frame; pass
rt_priority 0 where that matters more than the link's tail.

Needs ``CAP_SYS_NICE`` or an ``rtprio`` limit (``/etc/security/limits.conf``: ``@realtime - rtprio
20``; on the Jetson, run the car stack with ``sudo`` or give the user that limit). Where the
kernel refuses, the node runs on the normal scheduler and its summary says why. Linux only.
"""

from __future__ import annotations

import os

ZENOH_THREADS = ("rx-", "tx-", "net-", "acc-", "app-")
"""Name prefixes of Zenoh's runtime threads (its tokio runtimes: rx, tx, net, acceptor, app)."""


def _threads() -> list[tuple[int, str]]:
    out = []
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                out.append((int(tid), f.read().strip()))
        except OSError:
            continue  # the thread ended meanwhile
    return out


def check_priority(priority: int) -> None:
    """The ``rt_priority`` of a node's config: 0 (off) or a SCHED_FIFO priority."""
    if not 0 <= priority <= 99:
        raise ValueError(f"rt_priority must be in [0, 99], got {priority}")


def realtime(priority: int, prefixes: tuple[str, ...] = ZENOH_THREADS) -> dict:
    """Put this process's threads whose names start with one of ``prefixes`` on ``SCHED_FIFO`` at
    ``priority`` (1-99; 0 leaves everything as it is).

    Returns what was done: ``{"policy": "SCHED_FIFO", "priority", "threads": [names]}``, or
    ``{"policy": "SCHED_OTHER", "reason": ...}`` when off, unsupported or refused. Never raises.
    """
    if priority <= 0:
        return {"policy": "SCHED_OTHER", "reason": "off (rt_priority 0)"}
    if not hasattr(os, "sched_setscheduler") or not os.path.isdir("/proc/self/task"):
        return {"policy": "SCHED_OTHER", "reason": "no SCHED_FIFO on this platform"}
    param = os.sched_param(min(int(priority), os.sched_get_priority_max(os.SCHED_FIFO)))
    done = []
    for tid, name in _threads():
        if not name.startswith(prefixes):
            continue
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, param)
        except PermissionError as e:
            return {"policy": "SCHED_OTHER", "reason": f"SCHED_FIFO refused ({e.strerror}): needs CAP_SYS_NICE "
                                                       "or an rtprio limit; see snowlane.hil.sched"}
        except OSError:
            continue  # the thread ended meanwhile
        done.append(name)
    return {"policy": "SCHED_FIFO", "priority": param.sched_priority, "threads": sorted(set(done))}


def check_positive(cfg, names: tuple[str, ...]) -> None:
    """Each named field of a node's config is a positive finite number (NaN and inf are refused by name)."""
    import math

    for name in names:
        v = getattr(cfg, name)
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a positive finite number, got {v}")
