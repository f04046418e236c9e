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
