import os

import numpy as np
import pytest
from hypothesis import settings

from snowlane.contract.devices import T265Pose
from snowlane.logs import messages as m
from snowlane.logs.recorder import SessionRecorder, StepRecord

# property tests draw the same examples on every run (a suite that passes here passes in CI); set
# HYPOTHESIS_PROFILE=explore to draw new ones
settings.register_profile("repeatable", derandomize=True, print_blob=True)
settings.register_profile("explore", derandomize=False, max_examples=2000)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "repeatable"))


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def synthetic_recording(path, car_id="jetracer", corrupt=False, jump_at=None, steps=60, t265=True):
    """A hand-written session.mcap: straight driving at 0.5 m/s, every T265 sample (or none), optional faults."""
    meta = {"source": "hil", "car_id": car_id}
    with SessionRecorder(path, meta) as rec:
        rec.start_episode(0.0)
        t = 0.0
        for k in range(steps):
            t = k / 30 + (100.0 if jump_at is not None and k >= jump_at else 0.0)
            poses = [T265Pose(t + j / 200, 0.5 * (t + j / 200), 0.0, 0.0, 0.5, 0.0, 0.0, 3) for j in range(6)]
            rec.step(StepRecord(t + 1 / 30, k, (0,) * 6, (0.0, 0.3), (0.0, 0.3), np.zeros(7, np.float32),
                                {"progress": 0.1}, np.zeros((32, 32, 3), np.uint8), t265=poses if t265 else [],
                                frame_stamp_s=t, cmd_stamp_s=t))
            if corrupt and k == 10:
                rec.main.w.add_message(rec.main.channel(m.CMD_SENT), log_time=0, publish_time=0, data=b"\x00garbage",
                                       sequence=k)
        rec.end_episode(t, "duration")
    return path


SPLIT_FILES = {"tests/test_finetune.py": 2}
"""Files whose tests are dealt into this many xdist groups (the rest: one group per file)."""


def pytest_collection_modifyitems(config, items):
    """For ``make test`` (``-n 2 --dist loadgroup``): each test file is one xdist group, so its module fixtures are
    built once (as ``--dist loadfile`` did), except the files of :data:`SPLIT_FILES`, whose tests are dealt in turn
    into that many groups: test_finetune.py's four repair runs took ~1 000 s on one worker (session 28's
    ``--durations``); split, each half builds the module's fixtures (~70 s) and the two workers share the runs."""
    dealt: dict[str, int] = {}
    for item in items:
        path = item.nodeid.split("::")[0]
        group = path
        if path in SPLIT_FILES:
            k = dealt.get(path, 0)
            dealt[path] = k + 1
            group = f"{path}#{k % SPLIT_FILES[path]}"
        item.add_marker(pytest.mark.xdist_group(group))
