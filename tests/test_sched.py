"""Real-time scheduling of the link's threads: applied where the kernel allows, reported where not."""

import os
import threading

import pytest

from snowlane.hil import sched
from snowlane.hil.car import CarNodeConfig
from snowlane.hil.twin_node import TwinNodeConfig

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux scheduling API")


def _in_thread(fn):
    """Run ``fn`` in a thread whose native name is ``rx-selftest`` (one of Zenoh's prefixes)."""
    out = {}

    def body():
        with open("/proc/thread-self/comm", "w") as f:
            f.write("rx-selftest")
        out.update(res=fn(), policy=os.sched_getscheduler(0))

    t = threading.Thread(target=body)
    t.start()
    t.join()
    return out


def test_priority_zero_leaves_the_scheduler_alone():
    out = _in_thread(lambda: sched.realtime(0, ("rx-selftest",)))
    assert out["res"]["policy"] == "SCHED_OTHER" and "off" in out["res"]["reason"]
    assert out["policy"] == os.SCHED_OTHER


def test_the_calling_thread_runs_fifo_or_the_refusal_is_reported():
    out = _in_thread(lambda: sched.realtime(5, ("rx-selftest",)))
    if out["res"]["policy"] == "SCHED_FIFO":
        assert out["policy"] == os.SCHED_FIFO and out["res"]["priority"] == 5
    else:
        assert "refused" in out["res"]["reason"] and out["policy"] == os.SCHED_OTHER
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # only that thread, not the test process


def test_a_refusal_is_a_fallback_not_an_error(monkeypatch):
    def refuse(*_):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(sched, "_threads", lambda: [(101, "rx-0")])
    res = sched.realtime(10)
    assert res["policy"] == "SCHED_OTHER" and "CAP_SYS_NICE" in res["reason"]


def test_only_threads_with_the_named_prefixes_are_touched(monkeypatch):
    calls = []
    monkeypatch.setattr(sched, "_threads", lambda: [(101, "rx-0"), (102, "python"), (103, "tx-0"), (104, "net-1")])
    monkeypatch.setattr(os, "sched_setscheduler", lambda tid, policy, param: calls.append((tid, policy)))
    res = sched.realtime(10)
    assert sorted(calls) == [(101, os.SCHED_FIFO), (103, os.SCHED_FIFO), (104, os.SCHED_FIFO)]
    assert res["threads"] == ["net-1", "rx-0", "tx-0"]


def test_out_of_range_priorities_are_named():
    with pytest.raises(ValueError, match="rt_priority"):
        CarNodeConfig(rt_priority=120).validate()
    with pytest.raises(ValueError, match="rt_priority"):
        TwinNodeConfig(rt_priority=-1).validate()


def test_the_session_summary_says_how_the_link_was_scheduled():
    from snowlane.hil.session import format_summary

    text = format_summary({"scheduling": {"twin": {"policy": "SCHED_FIFO", "priority": 10, "threads": ["rx-0"]},
                                          "car": {"policy": "SCHED_OTHER", "reason": "SCHED_FIFO refused"}}})
    assert "twin SCHED_FIFO 10" in text and "car normal (SCHED_FIFO refused)" in text
