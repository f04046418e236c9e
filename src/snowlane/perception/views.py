"""Views of the twin camera's frames from another pose, or of another road, with their labels moved with them.

The road is flat, so a ground point maps exactly from one view to another (the camera's ground homography):
a frame can be re-seen from a car beside or turned from where it was (:func:`shifted_views`, the viewpoint
augmentation of ALVINN and PilotNet), or with the road ahead bent into a curve (:func:`bent_views`). Both the
perception pre-training (``perception train centerline --shift-m``) and the fine-tuning on a car's frames
(``fine-tune perception --shift-m / --bend``) use them. What lies above the horizon is kept as it was.
"""

from __future__ import annotations

import cv2
import numpy as np

from snowlane.contract.camera import CameraConfig
from snowlane.contract.lane import to_vehicle_frame

SHIFT_X = np.linspace(0.0, 1.5, 16)
"""Where a moved view's label is sampled and refitted (m ahead: the contract's look-ahead)."""


def sky_rows(cam: CameraConfig) -> np.ndarray:
    """Rows a ground warp keeps as they are: above the horizon, and the two just under it (they map from far away)."""
    sky = ~np.isfinite(cam.row_ground_depth())
    sky[: int(np.argmax(~sky)) + 2] = True
    return sky


def shifted_views(images: np.ndarray, coef: np.ndarray, dy: np.ndarray, dyaw: np.ndarray,
                  camera: CameraConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The twin camera's frames ``images`` (N, H, W, 3) as seen by a car ``dy`` (m, left) beside and ``dyaw`` (rad,
    left) turned from where it was, and their centreline labels ``coef`` (N, 4) in that car's frame.

    The road is flat, so the ground maps exactly (a homography from the old view's ground to the new one's); what
    is above the horizon is kept as it was (sky, far away); pixels the old view did not see repeat its border.
    This is the viewpoint augmentation of ALVINN (Pomerleau 1989) and PilotNet (Bojarski et al. 2016)."""
    n, h, w = images.shape[:3]
    cam = camera or CameraConfig(width=w, height=h)
    g0 = cam.ground_homography(0.0, 0.0, 0.0)
    sky = sky_rows(cam)
    out, labels = images.copy(), np.empty_like(coef, dtype=np.float64)
    for k in range(n):
        g1 = cam.ground_homography(0.0, float(dy[k]), float(dyaw[k]))
        warped = cv2.warpPerspective(images[k], g1 @ np.linalg.inv(g0), (w, h), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE)
        out[k, ~sky] = warped[~sky]
        vx, vy = to_vehicle_frame(SHIFT_X, np.polynomial.polynomial.polyval(SHIFT_X, coef[k]), 0.0, float(dy[k]),
                                  float(dyaw[k]))
        labels[k] = np.polynomial.polynomial.polyfit(vx, vy, 3)
    return out, labels.astype(coef.dtype)


def random_shifted_views(images: np.ndarray, coef: np.ndarray, rng: np.random.Generator, shift_m: float,
                         yaw_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`shifted_views` with each frame's move drawn from ``rng``: sideways within ``shift_m``, then turned
    within ``yaw_rad`` (all sideways moves drawn first, then all turns)."""
    return shifted_views(images, np.asarray(coef), rng.uniform(-shift_m, shift_m, len(images)),
                         rng.uniform(-yaw_rad, yaw_rad, len(images)))


def bend_source(cam: CameraConfig, bend: float, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where, in a frame of the ground as it is, the pixels ``(u, v)`` of the same view with the ground bent by
    ``bend`` lie: a ground point X ahead of the car (m) is moved ``bend * X**2`` to the left, so a road straight
    ahead becomes one of curvature ``2 * bend`` (1/m) from the car on. Pixels above the horizon map to themselves."""
    h = cam.ground_homography(0.0, 0.0, 0.0)
    g = np.linalg.inv(h) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    ground = g[2] != 0
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = g[0] / g[2], g[1] / g[2]
    ahead = ground & (x > 0) & np.isfinite(x)
    src = h @ np.stack([x, y - bend * x ** 2, np.ones(u.size)])
    with np.errstate(divide="ignore", invalid="ignore"):
        us, vs = src[0] / src[2], src[1] / src[2]
    us, vs = np.where(ahead, us, u.ravel()), np.where(ahead, vs, v.ravel())
    return us.reshape(u.shape), vs.reshape(v.shape)


def bent_views(images: np.ndarray, coef: np.ndarray, curvature: np.ndarray,
               camera: CameraConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The twin camera's frames ``images`` (N, H, W, 3) with the road ahead bent by ``curvature`` (1/m, + left), and
    their centreline labels ``coef`` (N, 4) bent with it (``c2 += curvature / 2``, exactly: every ground point X
    ahead moves ``curvature / 2 * X**2`` sideways, :func:`bend_source`).

    A reality's labelled frames come mostly from straight road (the labeller refuses most curves); bent, they are
    curves in the reality's own look. The bend keeps the lateral spacing at each distance, so the lane narrows by
    ``cos(atan(curvature * X))`` measured across it: on a curve of 0.5 /m 3 % at 0.5 m, 20 % at 1.5 m. Above the horizon the
    frame is kept (sky, far away); pixels the old view did not see repeat its border."""
    n, h, w = images.shape[:3]
    cam = camera or CameraConfig(width=w, height=h)
    sky = sky_rows(cam)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    out, labels = images.copy(), np.array(coef, dtype=np.float64, copy=True)
    for k in range(n):
        us, vs = bend_source(cam, float(curvature[k]) / 2, u, v)
        warped = cv2.remap(images[k], us.astype(np.float32), vs.astype(np.float32), cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
        out[k, ~sky] = warped[~sky]
        labels[k, 2] += float(curvature[k]) / 2
    return out, labels.astype(coef.dtype)
