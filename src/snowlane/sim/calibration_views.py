"""Camera-calibration photos as a reality's camera would take them (``snowlane camera capture``).

On a real JetRacer a user photographs a printed checkerboard held at varied poses, then one board
laid flat on the floor at a measured spot in front of the car (see ``docs/transfer.md``). Here the
twin takes the same photos through an emulated reality's camera: every delivered pixel's ray (the
profile's lens: distortion, capture aspect, mount yaw and roll; :func:`snowlane.sim.lens.pixel_rays`)
meets the board's plane, 3 x 3 rays per pixel for anti-aliasing, and the frame then goes through the
profile's tone curve, vignetting, sensor noise and JPEG. The floor board's placement has the error
of a tape measure (``placement_error``), so the mount found from it is as good as a user's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from snowlane.perception.rectify import Board, FloorBoard, write_board_file
from snowlane.sim.lens import Lens, camera_to_car, pixel_rays
from snowlane.sim.reality import CameraProfile, load_profile

_SS = 3  # rays per pixel side


def _checker(bx: np.ndarray, by: np.ndarray, board: Board) -> np.ndarray:
    """Reflectance (0..1) of board coordinates: black and white squares with a white margin of one square,
    NaN off the board."""
    i = np.floor(bx / board.square_m) + 1
    j = np.floor(by / board.square_m) + 1
    on_squares = (i >= 0) & (i <= board.cols) & (j >= 0) & (j <= board.rows)
    on_paper = (i >= -1) & (i <= board.cols + 1) & (j >= -1) & (j <= board.rows + 1)
    val = np.where(on_squares & ((i + j) % 2 == 0), 0.08, 0.92)
    return np.where(on_paper, val, np.nan)


def _sub_pixel_rays(profile: CameraProfile, width: int, height: int) -> np.ndarray:
    off = (np.arange(_SS) + 0.5) / _SS - 0.5
    u = (np.arange(width)[None, :, None, None] + off[None, None, None, :])
    v = (np.arange(height)[:, None, None, None] + off[None, None, :, None])
    u, v = np.broadcast_arrays(u, v)
    return pixel_rays(profile, width, height, u.astype(float), v.astype(float))  # (H, W, SS, SS, 3)


def _finish(reflectance: np.ndarray, background: np.ndarray, lens: Lens, rng: np.random.Generator) -> np.ndarray:
    """Average the sub-pixel samples, light the scene, and deliver it through the profile's sensor."""
    val = np.where(np.isnan(reflectance), background[..., None, None], reflectance).mean(axis=(2, 3))
    img = np.clip(val * 255.0, 0, 255).astype(np.uint8)
    img = np.repeat(img[..., None], 3, axis=2)
    return lens.sensor(lens.tone(img), rng)


def _background(shape: tuple[int, int], rng: np.random.Generator, level: float) -> np.ndarray:
    """A dim, smoothly varying room behind the board."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    a, b, c = rng.uniform(-0.15, 0.15, 3)
    return np.clip(level + a * x + b * y + c * x * y, 0.05, 0.95)


def board_views(profile: CameraProfile, width: int, height: int, board: Board = Board(), n: int = 40,
                seed: int = 0) -> list[np.ndarray]:
    """``n`` photos of a hand-held ``board``: 0.12-0.28 m away, tilted 20-55 deg, spread over the frame."""
    rng = np.random.default_rng(seed)
    lens = Lens(profile, width, height)
    rays = _sub_pixel_rays(profile, width, height)
    size = np.array([(board.cols - 1) * board.square_m, (board.rows - 1) * board.square_m])
    views = []
    for _ in range(n):
        # board orientation: tilt about a random in-plane axis, spin about its normal
        tilt, axis, spin = math.radians(rng.uniform(20, 55)), rng.uniform(0, 2 * math.pi), rng.uniform(-0.4, 0.4)
        k = np.array([math.cos(axis), math.sin(axis), 0.0])
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        r_tilt = np.eye(3) + math.sin(tilt) * kx + (1 - math.cos(tilt)) * kx @ kx
        c, s = math.cos(spin), math.sin(spin)
        Rb = r_tilt @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        dist = rng.uniform(0.12, 0.28)
        # centre the board somewhere inside the frame (in normalised undistorted coordinates)
        fx_half = math.tan(math.radians(profile.hfov_deg) / 2) * 0.45
        centre = np.array([rng.uniform(-fx_half, fx_half), rng.uniform(-fx_half, fx_half) / profile.capture_aspect, 1.0])
        tb = centre * dist - Rb @ np.array([size[0] / 2, size[1] / 2, 0.0])
        n_vec = Rb[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (n_vec @ tb) / (rays @ n_vec)
        pts = rays * t[..., None] - tb
        bxy = pts @ Rb[:, :2]
        refl = np.where(t > 0, _checker(bxy[..., 0], bxy[..., 1], board), np.nan)
        views.append(_finish(refl, _background((height, width), rng, rng.uniform(0.3, 0.6)), lens, rng))
    return views


def floor_view(profile: CameraProfile, width: int, height: int, floor: FloorBoard = FloorBoard(), seed: int = 0,
               placement_error: tuple[float, float] = (0.005, 0.5)) -> np.ndarray:
    """The photo of ``floor``'s board lying on the floor; it lies where the user measured it, give or take
    ``placement_error`` (m, deg: one sigma of each coordinate and of the angle)."""
    rng = np.random.default_rng(seed + 7_919)
    lens = Lens(profile, width, height)
    rays = _sub_pixel_rays(profile, width, height)
    R, eye = camera_to_car(profile)
    car_rays = rays @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(car_rays[..., 2] < -1e-6, -eye[2] / car_rays[..., 2], np.nan)
    pts = eye + car_rays * t[..., None]
    err_m, err_deg = placement_error
    true = FloorBoard(floor.board, (floor.origin_m[0] + rng.normal(0, err_m), floor.origin_m[1] + rng.normal(0, err_m)),
                      floor.yaw_deg + rng.normal(0, err_deg))
    Rb, tb = true.to_car()
    bxy = (pts - tb) @ Rb[:, :2]
    refl = _checker(bxy[..., 0], bxy[..., 1], floor.board)
    return _finish(refl, np.full((height, width), 0.45), lens, rng)


@dataclass(frozen=True)
class CaptureConfig:
    """Arguments of ``snowlane camera capture``."""

    reality: str = "jetracer-tatami"
    """The reality whose camera takes the photos (a name, 'random:<seed>' or a profile file)."""
    out: str = "runs/camera"
    """Folder for view-NNN.png, floor.png and board.json."""
    views: int = 40
    """Photos of the hand-held board."""
    size: int = 224
    """Frame side (px): the size the car's camera delivers."""
    seed: int = 0

    def validate(self) -> None:
        if not 8 <= self.views <= 500:
            raise ValueError(f"views must be in [8, 500], got {self.views}")
        if not 32 <= self.size <= 2048:
            raise ValueError(f"size must be in [32, 2048], got {self.size}")


def capture(cfg: CaptureConfig) -> dict:
    """Write the calibration photos a user would take, and the ``board.json`` that says what they show."""
    cfg.validate()
    profile = load_profile(cfg.reality)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    board, floor = Board(), FloorBoard()
    for k, img in enumerate(board_views(profile.camera, cfg.size, cfg.size, board, cfg.views, cfg.seed)):
        cv2.imwrite(str(out / f"view-{k:03d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(out / "floor.png"), cv2.cvtColor(floor_view(profile.camera, cfg.size, cfg.size, floor, cfg.seed),
                                                     cv2.COLOR_RGB2BGR))
    write_board_file(out / "board.json", board, floor)
    return {"out": str(out), "views": cfg.views, "size": cfg.size, "reality": cfg.reality}
