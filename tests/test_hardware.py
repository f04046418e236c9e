"""The hardware devices against small fakes of NvidiaRacecar, CSICamera and pyrealsense2."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from snowlane.real.calibration import Calibration
from snowlane.real.devices import Command
from snowlane.real.hardware import CSICameraDevice, RacecarActuators, RealSenseT265, run_hardware, t265_to_planar
from snowlane.real.stack import CarStack


class FakeRacecar:  # jetracer.nvidia_racecar.NvidiaRacecar's traits
    steering = throttle = 0.0
    steering_gain, steering_offset, throttle_gain = -0.65, 0.0, 0.8


class FakeCSICamera:  # jetcam.csi_camera.CSICamera: value + observe(callback, names='value')
    def __init__(self):
        self.running = False
        self.callbacks = []

    def observe(self, cb, names):
        assert names == "value"
        self.callbacks.append(cb)

    def push(self, bgr):
        for cb in self.callbacks:
            cb({"new": bgr})


def v3(x, y, z):
    return SimpleNamespace(x=x, y=y, z=z)


class FakeRS:  # the parts of pyrealsense2 the pose pipeline uses
    class stream:
        pose = "pose"

    class config:
        def enable_stream(self, s):
            self.s = s

    class pipeline:
        def start(self, cfg, callback):
            self.callback = callback

        def stop(self):
            self.stopped = True


def test_racecar_gets_the_calibration_and_clipped_commands():
    car = FakeRacecar()
    act = RacecarActuators(Calibration(steering_gain=-0.6, steering_offset=0.05, throttle_gain=0.5), car=car)
    assert (car.steering_gain, car.steering_offset, car.throttle_gain) == (-0.6, 0.05, 0.5)
    act.write(Command(1.7, -0.4))
    assert car.steering == 1.0 and car.throttle == -0.4
    act.close()
    assert car.throttle == 0.0


def test_csi_camera_keeps_the_newest_frame_in_rgb():
    cam = FakeCSICamera()
    dev = CSICameraDevice(camera=cam)
    assert cam.running and dev.latest() is None
    bgr = np.zeros((4, 4, 3), np.uint8)
    bgr[..., 0] = 255  # blue in BGR
    cam.push(bgr)
    cam.push(bgr)
    f = dev.latest()
    assert f.seq == 2 and f.image[0, 0].tolist() == [0, 0, 255]


def test_t265_axes_map_to_the_planar_frame():
    # 1 m forward is -Z in the T265 frame; a 90 deg left turn is +90 deg about +Y
    q = SimpleNamespace(x=0.0, y=math.sin(math.pi / 4), z=0.0, w=math.cos(math.pi / 4))
    x, y, yaw, vx, vy, wz = t265_to_planar(v3(-0.2, 0, -1.0), v3(0, 0, -0.5), q, v3(0, 0.3, 0))
    assert (x, y, vx, wz) == pytest.approx((1.0, 0.2, 0.5, 0.3)) and yaw == pytest.approx(math.pi / 2)
    pipe = FakeRS.pipeline()
    t265 = RealSenseT265(pipeline=pipe, rs=FakeRS)
    data = SimpleNamespace(translation=v3(0, 0, -1), velocity=v3(0, 0, 0), rotation=SimpleNamespace(x=0, y=0, z=0, w=1),
                           angular_velocity=v3(0, 0, 0), acceleration=v3(0.5, 0, -2.0), tracker_confidence=2)
    frame = SimpleNamespace(as_pose_frame=lambda: SimpleNamespace(get_pose_data=lambda: data), get_timestamp=lambda: 5.0)
    pipe.callback(frame)
    (s,) = t265.drain()
    assert s.x == pytest.approx(1.0) and s.confidence == 2 and t265.drain() == []
    assert (s.ax, s.ay) == pytest.approx((2.0, -0.5))


def test_hardware_loop_stops_without_frames():
    car = FakeRacecar()

    class NoFrames:
        def latest(self):
            return None

    class NoOdom:
        def drain(self):
            return []

    out = run_hardware(CarStack(None), NoFrames(), NoOdom(), RacecarActuators(Calibration(), car=car), duration_s=0.1)
    assert out["commands"] >= 2 and out["frames"] == 0 and car.throttle == 0.0
