"""The car's camera, calibrated, and its frames re-seen through the twin's camera.

A real JetRacer's camera is not the twin's: another lens (wide angle, barrel distortion, a 4:3
capture squeezed square), mounted at another height, pitch, yaw and roll. A network trained on the
twin's frames sees the road in the wrong place. Two steps undo it:

1. **calibration** (:func:`calibrate`), the standard OpenCV procedure: photos of a printed
   checkerboard held at varied poses give the intrinsics and distortion
   (``cv2.calibrateCamera``); one photo of a board lying flat on the floor at a measured spot in
   front of the car gives the mount (``cv2.solvePnP``: the camera's pose in the car's frame);
2. **rectification** (:class:`Rectifier`): every pixel of a target camera (the twin's nominal
   one) is a ray; where it meets the floor, that point is projected into the real camera with its
   calibration (``cv2.projectPoints``), and one ``cv2.remap`` resamples the frame. The floor, and
   the lane markings on it, then look exactly as the twin's camera would see them from the twin's
   mount; things above the floor (snowflakes, objects) are only approximately placed.

Frames: the car's frame is x forward, y left, z up, origin on the floor under mid-axles; camera
frames are OpenCV's (x right, y down, z forward).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from snowlane.contract.camera import CameraConfig
from snowlane.contract.files import read_json


@dataclass(frozen=True)
class Board:
    """A printed checkerboard: inner corners and square size."""

    cols: int = 9
    """Inner corners along the board's width."""
    rows: int = 6
    """Inner corners along its height."""
    square_m: float = 0.025
    """Side of one square (m)."""

    def object_points(self) -> np.ndarray:
        """(rows*cols, 3) corner positions on the board (m), row-major as OpenCV finds them, z = 0."""
        g = np.mgrid[0:self.cols, 0:self.rows].T.reshape(-1, 2) * self.square_m
        return np.c_[g, np.zeros(len(g))].astype(np.float32)

    def validate(self) -> None:
        if self.cols < 3 or self.rows < 3 or self.cols == self.rows or self.square_m <= 0:
            raise ValueError(f"a checkerboard needs >= 3 inner corners each way, a different count on each side "
                             f"(so its orientation is unambiguous) and a positive square; got {self}")


@dataclass(frozen=True)
class FloorBoard:
    """Where the floor board lies: its first inner corner and its axes in the car's frame (a tape measure)."""

    board: Board = field(default_factory=lambda: Board(9, 6, 0.04))
    origin_m: tuple[float, float] = (0.26, 0.16)
    """(x ahead of mid-axles, y left) of the first inner corner (m)."""
    yaw_deg: float = -90.0
    """Direction of the board's first axis (along its width) in the car's frame (deg from x, + left):
    -90: the width runs across the car, left to right, and rows run ahead (the default placement)."""

    def to_car(self) -> tuple[np.ndarray, np.ndarray]:
        """(R, t): board coordinates -> car frame. The board's second axis is its first turned 90 deg to the
        left (ahead, when the first runs across the car left to right)."""
        a = math.radians(self.yaw_deg)
        e1 = np.array([math.cos(a), math.sin(a), 0.0])
        e2 = np.array([-math.sin(a), math.cos(a), 0.0])
        e3 = np.cross(e1, e2)
        return np.stack([e1, e2, e3], axis=1), np.array([*self.origin_m, 0.0])


@dataclass
class CameraCalibration:
    """What :func:`calibrate` finds: the lens and where it sits on the car."""

    width: int
    height: int
    K: list
    """3x3 intrinsics of a (width x height) frame."""
    dist: list
    """OpenCV distortion coefficients (rational model: k1, k2, p1, p2, k3, k4, k5, k6)."""
    R: list
    """3x3 rotation, car frame -> camera frame."""
    t: list
    """OpenCV's translation: x_cam = R x_car + t (the lens sits at -R^T t, :attr:`position_m`)."""
    rms_px: float = float("nan")
    """Reprojection error of the intrinsics fit (px)."""
    views: int = 0
    """Board views the intrinsics used."""
    floor_rms_px: float = float("nan")
    """Reprojection error of the mount's fit to the floor board (px)."""

    @property
    def position_m(self) -> np.ndarray:
        """The lens in the car's frame (m)."""
        return -np.asarray(self.R).T @ np.asarray(self.t)

    def mount(self) -> dict:
        """Height, forward offset, pitch, yaw and roll of the mount (the reality profile's camera fields)."""
        R = np.asarray(self.R)
        fwd, down = R[2], R[1]  # the camera's z and y axes in the car's frame
        pitch = math.degrees(math.asin(-fwd[2]))
        yaw = math.degrees(math.atan2(fwd[1], fwd[0]))
        # roll: the camera's down axis against the down axis of an unrolled camera with this pitch and yaw
        right0 = np.cross(fwd, [0.0, 0.0, 1.0])
        right0 /= np.linalg.norm(right0)
        down0 = np.cross(fwd, right0)
        roll = math.degrees(math.atan2(float(np.dot(np.cross(down0, down), fwd)), float(np.dot(down0, down))))
        p = self.position_m
        return {"mount_height_m": float(p[2]), "mount_forward_m": float(p[0]), "mount_left_m": float(p[1]),
                "pitch_deg": pitch, "yaw_deg": yaw, "roll_deg": roll}

    def scaled(self, width: int, height: int) -> CameraCalibration:
        """The same camera delivering ``width`` x ``height`` frames (a resize of the calibrated ones)."""
        if (width, height) == (self.width, self.height):
            return self
        sx, sy = width / self.width, height / self.height
        K = np.asarray(self.K, float).copy()
        K[0, 0], K[1, 1] = K[0, 0] * sx, K[1, 1] * sy
        K[0, 2], K[1, 2] = (K[0, 2] + 0.5) * sx - 0.5, (K[1, 2] + 0.5) * sy - 0.5  # pixel centres
        return dataclasses.replace(self, width=width, height=height, K=K.tolist())

    def hfov_deg(self) -> float:
        return math.degrees(2 * math.atan((self.width / 2) / float(np.asarray(self.K)[0, 0])))

    def save(self, path) -> Path:
        path = Path(path)
        path.write_text(json.dumps({"kind": "snowlane camera calibration", **asdict(self), "mount": self.mount(),
                                    "hfov_deg": self.hfov_deg()}, indent=2))
        return path

    @staticmethod
    def load(path) -> CameraCalibration:
        raw = read_json(path, "camera calibration")
        if not isinstance(raw, dict) or raw.get("kind") != "snowlane camera calibration":
            raise ValueError(f"{path} is not a snowlane camera calibration (write one with 'snowlane camera calibrate')")
        try:
            cal = CameraCalibration(int(raw["width"]), int(raw["height"]), raw["K"], raw["dist"], raw["R"], raw["t"],
                                    float(raw.get("rms_px", "nan")), int(raw.get("views", 0)),
                                    float(raw.get("floor_rms_px", "nan")))
            shapes = {"K": (3, 3), "R": (3, 3), "t": (3,)}
            for k, s in shapes.items():
                if np.asarray(getattr(cal, k), float).shape != s:
                    raise ValueError(f"field {k} must be {s}")
            if not np.all(np.isfinite(np.asarray(cal.K, float))) or cal.width <= 0 or cal.height <= 0:
                raise ValueError("intrinsics must be finite and the frame size positive")
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"camera calibration {path}: {e}") from None
        return cal


# ---------------------------------------------------------------------------- calibration
def find_corners(image: np.ndarray, board: Board) -> np.ndarray | None:
    """Sub-pixel inner corners of ``board`` in an RGB or grey image, or None when the board is not found whole.

    A car camera's frames are small (224 px): the search also runs on the frame upsampled 2x and 3x, where
    foreshortened squares a few pixels tall are still found, and refines the corners there.
    """
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)
    for scale in (1, 2, 3):
        g = grey if scale == 1 else cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
        ok, corners = cv2.findChessboardCorners(g, (board.cols, board.rows),
                                                cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if ok:
            win = 1 + 2 * scale
            fine = cv2.cornerSubPix(g, corners, (win, win), (-1, -1), crit).reshape(-1, 2)
            return (fine + 0.5) / scale - 0.5  # pixel centres of the upsampled frame -> the frame's
    return None


def calibrate(views: list[np.ndarray], floor: np.ndarray, board: Board = Board(),
              floor_board: FloorBoard = FloorBoard(), min_views: int = 8) -> tuple[CameraCalibration, dict]:
    """Intrinsics from hand-held ``views`` of ``board``, the mount from the ``floor`` photo of ``floor_board``.

    Returns the calibration and a report (views found and used, per-view errors). Raises ValueError
    with what to re-take when too few boards are found or the floor board is not.
    """
    board.validate()
    floor_board.board.validate()
    if not views:
        raise ValueError("no board views: photograph the hand-held board 10-20 times at varied tilts and places")
    h, w = views[0].shape[:2]
    found, skipped = [], []
    for k, img in enumerate(views):
        if img.shape[:2] != (h, w):
            skipped.append((k, f"size {img.shape[1]}x{img.shape[0]}, not {w}x{h}"))
            continue
        c = find_corners(img, board)
        if c is None:
            skipped.append((k, "board not found whole"))
        else:
            found.append(c)
    if len(found) < min_views:
        raise ValueError(f"the {board.cols}x{board.rows} board was found in {len(found)} of {len(views)} views; "
                         f"at least {min_views} are needed: take more photos with the whole board in view, "
                         f"tilted in different directions and reaching the frame's corners")
    obj = board.object_points()
    # the rational model (k1..k6) fits wide-angle barrel lenses that the 5-term one leaves pixels off
    rms, K, dist, _, _ = cv2.calibrateCamera([obj] * len(found), [c.astype(np.float32) for c in found], (w, h),
                                             None, None, flags=cv2.CALIB_RATIONAL_MODEL)
    fc = find_corners(floor, floor_board.board) if floor.shape[:2] == (h, w) else None
    if fc is None:
        raise ValueError(f"the floor board ({floor_board.board.cols}x{floor_board.board.rows} inner corners) was not "
                         f"found in the floor photo: lay it flat, whole in view, at the measured spot")
    Rb, tb = floor_board.to_car()
    car_pts = (floor_board.board.object_points().astype(float) @ Rb.T + tb).astype(np.float32)
    # OpenCV may list a board's corners from any of its four corners, rows or columns first (its inner corners
    # look alike every way round): keep the order, and the pose, that puts the camera above the floor looking ahead
    best = None
    grid = fc.reshape(floor_board.board.rows, floor_board.board.cols, 2)
    for order in (grid, grid[::-1], grid[:, ::-1], grid[::-1, ::-1]):
        order = np.ascontiguousarray(order.reshape(-1, 2))
        # a flat board has two poses that image alike (IPPE returns both); keep the physical one
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(car_pts, order.astype(np.float32), K, dist, flags=cv2.SOLVEPNP_IPPE)
        for rvec, tvec in zip(rvecs[:n], tvecs[:n]):
            rvec, tvec = cv2.solvePnPRefineLM(car_pts, order.astype(np.float32), K, dist, rvec, tvec)
            R, _ = cv2.Rodrigues(rvec)
            proj, _ = cv2.projectPoints(car_pts, rvec, tvec, K, dist)
            err = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - order) ** 2, axis=1))))
            above = (-R.T @ tvec.ravel())[2] > 0 and R[1, 2] < 0  # lens above the floor, image 'down' pointing down
            if R[2, 0] > 0 and above and (best is None or err < best[0]):
                best = (err, R, tvec)
    if best is None:
        raise ValueError("the floor board's pose could not be solved with the camera looking ahead: check the board's "
                         "placement (--floor-origin, --floor-yaw) and re-take the floor photo")
    floor_rms, R, tvec = best
    cal = CameraCalibration(w, h, K.tolist(), dist.ravel().tolist(), R.tolist(), tvec.ravel().tolist(), float(rms),
                            len(found), floor_rms)
    return cal, {"views": len(views), "views_used": len(found), "skipped": [f"view {k}: {r}" for k, r in skipped],
                 "rms_px": float(rms), "floor_rms_px": floor_rms, "mount": cal.mount(), "hfov_deg": cal.hfov_deg()}


# ---------------------------------------------------------------------------- rectification
def nominal_camera(width: int, height: int) -> CameraConfig:
    """The twin's camera (the one its networks were trained on) at a frame size."""
    return CameraConfig(width=width, height=height)


class Rectifier:
    """Callable: a frame of the calibrated camera -> the frame ``target`` would see from its own mount.

    Floor points map exactly; pixels above the horizon take the direction ``far_m`` away. Target
    pixels the real camera does not see (:attr:`valid` is False there) take the frame's corner pixel.
    """

    def __init__(self, cal: CameraCalibration, target: CameraConfig, far_m: float = 30.0):
        self.cal, self.target = cal, target
        K, dist = np.asarray(cal.K, float), np.asarray(cal.dist, float)
        R, t = np.asarray(cal.R, float), np.asarray(cal.t, float)
        # target pixel rays in the car frame
        rot, eye = target.world_to_camera(0.0, 0.0, 0.0)  # rows: right, down, forward in the car frame
        u, v = np.meshgrid(np.arange(target.width, dtype=float), np.arange(target.height, dtype=float))
        Kt = target.intrinsics()
        rays_cam = np.stack([(u - Kt[0, 2]) / Kt[0, 0], (v - Kt[1, 2]) / Kt[1, 1], np.ones_like(u)], axis=-1)
        rays = rays_cam @ rot  # (H, W, 3) in the car frame (rot is orthonormal: cam -> car is rot.T)
        down = -rays[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(down > 1e-6, eye[2] / down, np.inf)
        s = np.minimum(s, far_m / np.maximum(np.linalg.norm(rays[..., :2], axis=-1), 1e-6))
        pts = eye + rays * s[..., None]
        # keep points the real lens can image: in front of it and within the radius its calibration covered
        cam = pts.reshape(-1, 3) @ R.T + t
        ahead = cam[:, 2] > 1e-3
        corners = np.array([[0, 0], [cal.width - 1, 0], [0, cal.height - 1], [cal.width - 1, cal.height - 1]], float)
        r_max = np.linalg.norm(cv2.undistortPoints(corners[:, None], K, dist).reshape(-1, 2), axis=1).max() * 1.05
        xy = cam[:, :2] / np.maximum(cam[:, 2:3], 1e-3)
        inside = ahead & (np.linalg.norm(xy, axis=1) <= r_max)
        px, _ = cv2.projectPoints(cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
        px = px.reshape(-1, 2)
        px[~inside] = -1.0
        mx = px[:, 0].reshape(target.height, target.width).astype(np.float32)
        my = px[:, 1].reshape(target.height, target.width).astype(np.float32)
        self.valid = (inside & (px[:, 0] >= 0) & (px[:, 0] <= cal.width - 1) & (px[:, 1] >= 0)
                      & (px[:, 1] <= cal.height - 1)).reshape(target.height, target.width)
        self.maps = cv2.convertMaps(mx, my, cv2.CV_16SC2)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        if image.shape[:2] != (self.cal.height, self.cal.width):
            image = cv2.resize(image, (self.cal.width, self.cal.height), interpolation=cv2.INTER_AREA)
        return cv2.remap(image, self.maps[0], self.maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


class TwinView:
    """Callable: a frame of the calibrated camera, of any size -> the twin's camera's view of it at that size
    (one :class:`Rectifier` per frame size, built on first use)."""

    def __init__(self, cal: CameraCalibration):
        self.cal = cal
        self._rectifiers: dict[tuple[int, int], Rectifier] = {}

    def rectifier(self, width: int, height: int) -> Rectifier:
        if (height, width) not in self._rectifiers:
            self._rectifiers[(height, width)] = Rectifier(self.cal.scaled(width, height), nominal_camera(width, height))
        return self._rectifiers[(height, width)]

    def __call__(self, image: np.ndarray) -> np.ndarray:
        return self.rectifier(image.shape[1], image.shape[0])(image)


# ---------------------------------------------------------------------------- folders of photos
BOARD_FILE = "board.json"


def write_board_file(path, board: Board, floor: FloorBoard) -> Path:
    """``board.json``: the hand-held board and where the floor board lies (what the photos show)."""
    path = Path(path)
    path.write_text(json.dumps({"board": asdict(board), "floor": {"board": asdict(floor.board),
                                                                   "origin_m": list(floor.origin_m),
                                                                   "yaw_deg": floor.yaw_deg}}, indent=2))
    return path


def read_board_file(path) -> tuple[Board, FloorBoard]:
    try:
        raw = json.loads(Path(path).read_text())
        board = Board(**raw["board"])
        f = raw["floor"]
        floor = FloorBoard(Board(**f["board"]), tuple(float(v) for v in f["origin_m"]), float(f.get("yaw_deg", -90.0)))
    except FileNotFoundError:
        raise ValueError(f"{path} is missing: it says which board the photos show and where the floor board lies "
                         f"(see docs/transfer.md)") from None
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: not a board file ({type(e).__name__}: {e})") from None
    if len(floor.origin_m) != 2:
        raise ValueError(f"{path}: floor.origin_m must be [x, y] in metres")
    board.validate()
    floor.board.validate()
    return board, floor


def calibrate_folder(folder, out: str = "") -> dict:
    """``snowlane camera calibrate``: view-*.png, floor.png and board.json in ``folder`` -> a calibration file."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"{folder}: no such folder")
    board, floor = read_board_file(folder / BOARD_FILE)

    def read(p: Path) -> np.ndarray:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"{p} is not an image")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    views = [read(p) for p in sorted(folder.glob("view-*.png"))]
    if not (folder / "floor.png").exists():
        raise ValueError(f"{folder}/floor.png is missing: photograph the floor board at the spot board.json gives")
    cal, rep = calibrate(views, read(folder / "floor.png"), board, floor)
    path = cal.save(out or folder / "camera.json")
    return {"calibration": str(path), **rep}


def format_calibration(r: dict) -> str:
    m = r["mount"]
    lines = [f"camera calibration -> {r['calibration']}",
             f"  board found in {r['views_used']} of {r['views']} views, reprojection {r['rms_px']:.2f} px; "
             f"floor board {r['floor_rms_px']:.2f} px",
             f"  hfov {r['hfov_deg']:.1f} deg; lens {m['mount_height_m'] * 100:.1f} cm up, "
             f"{m['mount_forward_m'] * 100:.1f} cm ahead of mid-axles; pitch {m['pitch_deg']:.2f}, "
             f"yaw {m['yaw_deg']:.2f}, roll {m['roll_deg']:.2f} deg"]
    return "\n".join(lines)
