"""Hardware devices for a real JetRacer: NvidiaRacecar, jetcam's CSICamera, a pyrealsense2 T265.

Each library is imported only when its device is built, so nothing here is needed off the car.
Written against the libraries' public APIs (docs/reference.md) and tested here with small fakes of
those classes; **untested on hardware**. Install on the Jetson: NVIDIA-AI-IOT/jetracer and
jetcam from source, librealsense 2.53.1 (the last release with T265 support) with its Python
bindings (pyrealsense2).
"""

from __future__ import annotations

import math
import threading
import time

import cv2
import numpy as np

from snowlane.real.calibration import Calibration
from snowlane.real.devices import Command, Frame, T265Pose


class RacecarActuators:
    """``jetracer.nvidia_racecar.NvidiaRacecar``: steering/throttle traits, gains set from the calibration."""

    def __init__(self, cal: Calibration, car=None):
        if car is None:
            from jetracer.nvidia_racecar import NvidiaRacecar

            car = NvidiaRacecar()
        self.car = car
        car.steering_gain = cal.steering_gain
        car.steering_offset = cal.steering_offset
        car.throttle_gain = cal.throttle_gain
        car.steering, car.throttle = 0.0, 0.0

    def write(self, cmd: Command) -> None:
        self.car.steering = float(max(-1.0, min(1.0, cmd.steering)))
        self.car.throttle = float(max(-1.0, min(1.0, cmd.throttle)))

    def close(self) -> None:
        self.car.throttle = 0.0


class CSICameraDevice:
    """``jetcam.csi_camera.CSICamera`` in running mode: ``camera.value`` is always the newest frame."""

    def __init__(self, width: int = 224, height: int = 224, fps: int = 30, camera=None):
        if camera is None:
            from jetcam.csi_camera import CSICamera

            camera = CSICamera(width=width, height=height, capture_width=640, capture_height=480, capture_fps=fps)
        self.camera = camera
        self.lock = threading.Lock()
        self.seq = 0
        self.frame: Frame | None = None
        camera.running = True
        camera.observe(self._on_value, names="value")

    def _on_value(self, change) -> None:
        bgr = change["new"]
        if bgr is None:
            return
        with self.lock:
            self.seq += 1
            self.frame = Frame(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), time.monotonic(), self.seq)

    def latest(self) -> Frame | None:
        with self.lock:
            return self.frame

    def close(self) -> None:
        self.camera.running = False


def t265_to_planar(translation, velocity, rotation, angular_velocity) -> tuple[float, ...]:
    """T265 frame (+X right, +Y up, +Z back) -> planar world (x forward, y left, yaw about up).

    Forward = -Z, left = -X. Yaw is the rotation about the T265's +Y axis.
    """
    x, y = -translation.z, -translation.x
    vx, vy = -velocity.z, -velocity.x
    qx, qy, qz, qw = rotation.x, rotation.y, rotation.z, rotation.w
    yaw = math.atan2(2.0 * (qw * qy + qx * qz), 1.0 - 2.0 * (qy * qy + qx * qx))
    return x, y, yaw, vx, vy, angular_velocity.y


class RealSenseT265:
    """A ``pyrealsense2`` pose pipeline; a callback collects every ``rs2_pose`` sample."""

    def __init__(self, pipeline=None, rs=None):
        if rs is None:
            import pyrealsense2 as rs
        self.rs = rs
        self.samples: list[T265Pose] = []
        self.lock = threading.Lock()
        self.seq = 0
        self.pipe = pipeline or rs.pipeline()
        cfg = rs.config()
        cfg.enable_stream(rs.stream.pose)
        self.pipe.start(cfg, self._on_frame)

    def _on_frame(self, frame) -> None:
        pose_frame = frame.as_pose_frame() if hasattr(frame, "as_pose_frame") else frame
        if not pose_frame:
            return
        d = pose_frame.get_pose_data()
        x, y, yaw, vx, vy, wz = t265_to_planar(d.translation, d.velocity, d.rotation, d.angular_velocity)
        with self.lock:
            self.seq += 1
            # host clock, like the camera frames: the watchdog compares the two
            self.samples.append(T265Pose(time.monotonic(), x, y, yaw, vx, vy, wz,
                                         int(d.tracker_confidence), self.seq,
                                         ax=-d.acceleration.z, ay=-d.acceleration.x))

    def drain(self) -> list[T265Pose]:
        with self.lock:
            out, self.samples = self.samples, []
        return out

    def close(self) -> None:
        self.pipe.stop()


def run_hardware(stack, camera, odometry, actuators, duration_s: float, rate_hz: float = 30.0) -> dict:
    """The car loop on real devices: newest frame -> stack -> actuators, watchdog stop when stale."""
    period = 1.0 / rate_hz
    t_end = time.monotonic() + duration_s
    commands = 0
    try:
        while time.monotonic() < t_end:
            t0 = time.monotonic()
            frame = camera.latest()
            poses = odometry.drain()
            cmd = stack.step(frame, poses, t0) if frame is not None else None
            if cmd is None:
                stack.odometry(poses, t0)
                if stack.watchdog.check(t0) or frame is None:
                    cmd = stack.stop(t0, frame.stamp_s if frame is not None else 0.0)
            actuators.write(cmd)
            commands += 1
            time.sleep(max(0.0, period - (time.monotonic() - t0)))
    finally:
        actuators.write(Command(0.0, 0.0))
    return {"commands": commands, "frames": stack.stats.frames, "watchdog_trips": len(stack.watchdog.trips),
            "compute_ms_mean": float(np.mean(stack.stats.compute_ms)) if stack.stats.compute_ms else None}
