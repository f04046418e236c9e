"""The perception pipeline the env's ``perceived`` mode and the car stack share.

camera frame -> (rectified to the twin's camera, when the car's camera is calibrated:
:mod:`snowlane.perception.rectify`) -> (desnowing network) -> centreline DCNN -> c0..c3 -> (d, phi)
derived from the cubic (:func:`~snowlane.perception.centerline.pose_from_coefficients`). Torch runs on one thread
per pipeline: a car has a few cores, and evaluation runs one process per core.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from snowlane.perception.centerline import SHIPPED_WEIGHTS as CENTERLINE_WEIGHTS
from snowlane.perception.centerline import load_centerline, pose_from_coefficients
from snowlane.perception.desnow import SHIPPED_WEIGHTS as DESNOW_WEIGHTS
from snowlane.perception.desnow import load_desnow
from snowlane.perception.rectify import CameraCalibration, TwinView

ENGINES = ("torch", "onnx")


@dataclass(frozen=True)
class Perceived:
    coefficients: np.ndarray
    """c0..c3 of the centreline in the vehicle frame (m)."""
    lateral_m: float
    """d derived from the cubic (m, > 0: car left of the centreline)."""
    heading_rad: float
    """phi derived from the cubic (rad, > 0: car turned left of the lane)."""
    desnowed: np.ndarray | None
    """The desnowed frame the DCNN saw (None when desnowing is off)."""
    rectified: np.ndarray | None = None
    """The frame re-seen through the twin's camera, at the frame's size (None without a camera calibration)."""


class PerceptionPipeline:
    """Callable: RGB uint8 frame (any size; resized to the DCNN's input) -> :class:`Perceived`."""

    def __init__(self, desnow_weights: str | Path = "", centerline_weights: str | Path = "", desnow: bool = True,
                 threads: int = 1, camera_calibration: str | Path = "", engine: str = "torch"):
        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
        if threads > 0:
            torch.set_num_threads(threads)
        self.engine = engine
        self.desnow = load_desnow(desnow_weights or DESNOW_WEIGHTS) if desnow else None
        self.dcnn = load_centerline(centerline_weights or CENTERLINE_WEIGHTS)
        h, w = (int(v) for v in self.dcnn.input_hw)
        self.input_hw = (h, w)
        self.sessions = None
        self.last_ms: dict[str, float] = {}
        """Milliseconds of the last frame's stages: prepare (rectify, resize), desnow, dcnn (with the cubic's d, phi)."""
        if engine == "onnx":  # the same nets, exported and run by ONNX Runtime (checked against torch in the tests)
            from snowlane.contract.engine import ort_session
            from snowlane.perception.onnx_nets import export_centerline_onnx, export_desnow_onnx

            self.sessions = {"centerline": ort_session(export_centerline_onnx(self.dcnn), max(threads, 1))}
            if self.desnow is not None:
                self.sessions["desnow"] = ort_session(export_desnow_onnx(self.desnow, h, w), max(threads, 1))
        self.rectify = TwinView(CameraCalibration.load(camera_calibration)) if camera_calibration else None
        """The frame as the twin's camera would see it from its mount (None without a camera calibration)."""

    def __call__(self, image: np.ndarray) -> Perceived:
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"perception needs an RGB uint8 image (H, W, 3), got {image.dtype} {image.shape}")
        t0 = time.perf_counter()
        rectified = None
        if self.rectify is not None:
            image = rectified = self.rectify(image)
        h, w = self.input_hw
        if image.shape[:2] != (h, w):
            image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
        t1 = time.perf_counter()
        desnowed = None
        if self.sessions is not None:
            x = np.ascontiguousarray(image)[None]
            if "desnow" in self.sessions:
                x = self.sessions["desnow"].run(None, {"image": x})[0]
                desnowed = x[0]
            t2 = time.perf_counter()
            coef = self.sessions["centerline"].run(None, {"image": x})[0][0].astype(np.float64)
        else:
            with torch.inference_mode():
                x = torch.from_numpy(image if image.flags.writeable and image.flags.c_contiguous else image.copy())
                x = x.permute(2, 0, 1)[None].float().div_(255.0)
                if self.desnow is not None:
                    x = self.desnow(x)
                    desnowed = (x[0].permute(1, 2, 0).numpy() * 255.0 + 0.5).astype(np.uint8)
                    x = torch.from_numpy(desnowed).permute(2, 0, 1)[None].float().div_(255.0)  # as in training
                t2 = time.perf_counter()
                coef = self.dcnn(x)[0].numpy().astype(np.float64)
        d, phi = pose_from_coefficients(coef)
        t3 = time.perf_counter()
        self.last_ms = {"prepare": (t1 - t0) * 1e3, "desnow": (t2 - t1) * 1e3, "dcnn": (t3 - t2) * 1e3}
        return Perceived(coef, d, phi, desnowed, rectified)
