"""A real camera's optics and sensor, applied to the twin's rendered pinhole frame.

The renderer draws an ideal pinhole image (square pixels) from :attr:`Lens.render_camera`: the
profile's mount height, forward offset and pitch, and a field of view wide enough to cover the
real lens. :meth:`Lens.__call__` then turns it into what the real camera delivers, each step a
small model that is skipped when its parameter is neutral:

1. geometry, one precomputed ``cv2.remap``: radial distortion ``x_u = x_d / (1 + k1 r^2 + k2 r^4)``
   (``x_d`` the delivered frame's normalised coordinates, ``r`` its radius in half-widths: 1 at the
   side edges; k1 < 0 is barrel distortion, as in OpenCV's sign convention),
   the mount's yaw and roll (a pure rotation of the camera, exactly a homography), and the
   capture aspect (jetcam squeezes a 640x480 capture into a square frame);
2. motion blur along the image's vertical, as long as the ground moves during the exposure;
3. vignetting (a fixed radial gain);
4. sensor noise from a seeded bank of noise frames;
5. JPEG compression.

Exposure, white balance and gamma are one per-channel lookup table, :meth:`Lens.tone`; the env
applies it to the scene (the episode's ground texture and the sky) once, not to every frame: a
per-pixel tone curve commutes with the warps (up to interpolation), and falling snow, composited
later, stays as bright as it is.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from snowlane.contract.camera import CameraConfig
from snowlane.sim.camera import SKY_RGB, level_bands, texture_pyramid
from snowlane.sim.reality import CameraProfile
from snowlane.sim.texture import TextureFrame

_MAX_RENDER_HFOV = 160.0


def distortion_factor(r2: np.ndarray, k1: float, k2: float) -> np.ndarray:
    """``1 + k1 r^2 + k2 r^4`` (``r`` in half-widths of the delivered frame)."""
    return 1.0 + k1 * r2 + k2 * r2 * r2


def mount_rotation(yaw_deg: float, roll_deg: float) -> np.ndarray:
    """The real camera's axes in the nominal camera's frame (OpenCV: x right, y down, z forward)."""
    a, b = math.radians(yaw_deg), math.radians(roll_deg)
    yaw = np.array([[math.cos(a), 0, -math.sin(a)], [0, 1, 0], [math.sin(a), 0, math.cos(a)]])  # + looks left
    roll = np.array([[math.cos(b), -math.sin(b), 0], [math.sin(b), math.cos(b), 0], [0, 0, 1]])
    return yaw @ roll


def intrinsics(profile: CameraProfile, width: int, height: int) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of the delivered frame: hfov across the width, the capture's aspect down the height."""
    half_x = math.tan(math.radians(profile.hfov_deg) / 2)
    half_y = half_x / profile.capture_aspect
    return (width / 2) / half_x, (height / 2) / half_y, width / 2 - 0.5, height / 2 - 0.5


def pixel_rays(profile: CameraProfile, width: int, height: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rays ``[x_u, y_u, 1]`` (the real camera's frame, OpenCV axes) seen by delivered pixels ``(u, v)``."""
    fx, fy, cx, cy = intrinsics(profile, width, height)
    factor = distortion_factor(((u - cx) ** 2 + (v - cy) ** 2) / (width / 2) ** 2, profile.k1, profile.k2)
    return np.stack([(u - cx) / fx / factor, (v - cy) / fy / factor, np.ones_like(u, dtype=float)], axis=-1)


def camera_to_car(profile: CameraProfile) -> tuple[np.ndarray, np.ndarray]:
    """(rotation real camera -> car frame, lens position in the car frame): the pitched nominal mount turned
    by the profile's yaw and roll."""
    nominal = CameraConfig(mount_height_m=profile.mount_height_m, mount_forward_m=profile.mount_forward_m,
                           pitch_deg=profile.pitch_deg)
    rot, eye = nominal.world_to_camera(0.0, 0.0, 0.0)  # car -> nominal camera
    return rot.T @ mount_rotation(profile.yaw_deg, profile.roll_deg), eye


def ground_points(profile: CameraProfile, width: int, height: int, far_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Where each delivered pixel's centre ray meets the road, in the car frame: ((H, W, 2) x, y in m,
    (H, W) whether it meets it within ``far_m`` of the lens; elsewhere the camera sees sky)."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rot, eye = camera_to_car(profile)
    rays = pixel_rays(profile, width, height, u, v) @ rot.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(rays[..., 2] < -1e-9, -eye[2] / rays[..., 2], np.inf)
    xy = eye[:2] + t[..., None] * rays[..., :2]
    ground = np.isfinite(t) & (np.hypot(*(xy - eye[:2]).transpose(2, 0, 1)) < far_m)
    return np.where(ground[..., None], xy, 0.0), ground


class Lens:
    """The camera of a reality profile for frames of ``width`` x ``height``."""

    def __init__(self, profile: CameraProfile, width: int, height: int, far_m: float = 12.0):
        p = self.p = profile
        self.width, self.height = width, height
        cx, cy = width / 2 - 0.5, height / 2 - 0.5
        geometric = p.k1 != 0 or p.k2 != 0 or p.yaw_deg != 0 or p.roll_deg != 0 or p.capture_aspect != 1.0
        render_hfov = p.hfov_deg
        self.maps = None
        if geometric:
            u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
            rays = pixel_rays(p, width, height, u, v) @ mount_rotation(p.yaw_deg, p.roll_deg).T
            ahead = rays[..., 2] > 1e-3
            xr = np.where(ahead, rays[..., 0] / np.maximum(rays[..., 2], 1e-3), 0.0)
            yr = np.where(ahead, rays[..., 1] / np.maximum(rays[..., 2], 1e-3), 0.0)
            need = max(np.abs(xr).max() / (width / 2), np.abs(yr).max() / (height / 2)) * 1.02  # per pixel
            render_hfov = min(math.degrees(2 * math.atan(need * width / 2)), _MAX_RENDER_HFOV)
            f_r = (width / 2) / math.tan(math.radians(render_hfov) / 2)
            mx = np.where(ahead, f_r * xr + cx, -1).astype(np.float32)
            my = np.where(ahead, f_r * yr + cy, -1).astype(np.float32)
            self.maps = cv2.convertMaps(mx, my, cv2.CV_16SC2)
        self.render_camera = CameraConfig(width=width, height=height, hfov_deg=render_hfov,
                                          mount_height_m=p.mount_height_m, mount_forward_m=p.mount_forward_m,
                                          pitch_deg=p.pitch_deg, far_m=far_m)
        # ground speed in pixels at the image's centre row, per m/s of driving (for motion blur)
        self.blur_px_per_mps = 0.0
        if p.motion_blur_s > 0:
            rows = self.render_camera.row_ground_range()
            mid = height * 3 // 4
            if np.isfinite(rows[mid]) and np.isfinite(rows[mid - 1]):
                self.blur_px_per_mps = 1.0 / max(abs(rows[mid - 1] - rows[mid]), 1e-6) * p.motion_blur_s
        photometric = p.exposure != 1.0 or p.gamma != 1.0 or tuple(p.white_balance) != (1.0, 1.0, 1.0)
        self.lut = None
        if photometric:
            x = np.arange(256) / 255.0
            lut = np.stack([np.clip(255.0 * np.clip(p.exposure * g * x, 0, 1) ** p.gamma + 0.5, 0, 255)
                            for g in p.white_balance], axis=-1)
            self.lut = lut.astype(np.uint8)[None]  # (1, 256, 3): one table per channel
        self.vignette = None
        if p.vignetting > 0:
            u, v = np.meshgrid(np.arange(width), np.arange(height))
            r2 = ((u - cx) / (width / 2)) ** 2 + ((v - cy) / (height / 2)) ** 2
            gain = 1.0 - p.vignetting * r2 / 2.0  # corners (r^2 = 2) lose the full fraction
            self.vignette = np.repeat(np.clip(gain * 255.0, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
        self.noise_bank = None
        if p.noise > 0:  # a fixed bank; each frame takes one at a random offset
            bank = np.random.default_rng(0).normal(0.0, p.noise, (4, height + 16, width + 16, 3))
            self.noise_bank = (np.clip(bank, 0, 255).astype(np.uint8), np.clip(-bank, 0, 255).astype(np.uint8))

    def tone(self, image: np.ndarray) -> np.ndarray:
        """Exposure, white balance and gamma of ``image`` (RGB uint8; itself when they are neutral)."""
        return image if self.lut is None else cv2.LUT(image, self.lut)

    def __call__(self, image: np.ndarray, speed_mps: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
        """The delivered frame for a rendered one (``image`` from :attr:`render_camera`); ``rng`` picks the
        sensor noise (needed when the profile has noise)."""
        return self.finish(self.geometry(image), speed_mps, rng)

    def geometry(self, image: np.ndarray) -> np.ndarray:
        """Distortion, mount yaw and roll, and capture aspect of a frame from :attr:`render_camera`."""
        if self.maps is None:
            return image
        return cv2.remap(image, self.maps[0], self.maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def finish(self, image: np.ndarray, speed_mps: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
        """Motion blur and the sensor of a frame already in the delivered geometry."""
        length = int(round(abs(speed_mps) * self.blur_px_per_mps))
        out = cv2.blur(image, (1, length)) if length >= 2 else image
        return self.sensor(out, rng)

    def sensor(self, image: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Vignetting, sensor noise and JPEG of an image already seen through the lens's geometry."""
        p, out = self.p, image
        if self.vignette is not None:
            out = cv2.multiply(out, self.vignette, scale=1 / 255)
        if self.noise_bank is not None:
            k = int(rng.integers(len(self.noise_bank[0])))
            dy, dx = (int(v) for v in rng.integers(0, 16, 2))
            pos, neg = (b[k, dy:dy + self.height, dx:dx + self.width] for b in self.noise_bank)
            out = cv2.subtract(cv2.add(out, pos), neg)
        if p.jpeg_quality > 0:  # RGB through a BGR codec: the round trip is consistent, chroma weights swap
            ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(p.jpeg_quality)])
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        return out


class LensRenderer:
    """The fast renderer drawn straight in a lens's delivered geometry (distortion, yaw, roll and aspect
    included): one ``cv2.remap`` of the texture pyramid per band of rows instead of a pinhole render and a
    second resampling through :meth:`Lens.geometry` (half the cost, one interpolation instead of two).

    Every delivered pixel sees a fixed point of the road in the car frame (:func:`ground_points`), so a
    pose only moves those points rigidly: each frame is one affine ``cv2.transform`` of them into texture
    coordinates and a remap. Rows share a pyramid level by their median lateral footprint, as in
    :class:`~snowlane.sim.camera.FastRenderer`; pixels that miss the road within ``far_m`` are sky.
    """

    def __init__(self, lens: Lens, texture: np.ndarray, frame: TextureFrame, levels: int = 6):
        self.lens, self.frame = lens, frame
        self.camera = CameraConfig(width=lens.width, height=lens.height, hfov_deg=lens.p.hfov_deg,
                                   mount_height_m=lens.p.mount_height_m, mount_forward_m=lens.p.mount_forward_m,
                                   pitch_deg=lens.p.pitch_deg, far_m=lens.render_camera.far_m)
        self.sky_rgb = SKY_RGB
        self._sky = None
        self.set_texture(texture, levels)
        xy, ground = ground_points(lens.p, lens.width, lens.height, self.camera.far_m)
        rows = np.flatnonzero(ground.any(axis=1))
        if len(rows) == 0:
            raise ValueError("the camera sees no road within far_m")
        self.first = int(rows[0])  # rows above it are all sky; below it every row sees some road
        if not ground[self.first:].any(axis=1).all():
            raise ValueError("the camera's road rows are not contiguous")
        step = np.hypot(*np.diff(xy, axis=1).transpose(2, 0, 1))  # lateral metres per pixel
        near = ground[:, 1:] & ground[:, :-1]
        footprint = np.array([np.median(step[r][near[r]]) if near[r].any() else np.inf
                              for r in range(self.first, lens.height)])
        self.bands = []  # (row0, row1, level, road points (rows, W, 2) float32, sky mask (uint8) or None)
        for i0, i1, k in level_bands(footprint / frame.texel_m, len(self.pyramid)):
            r0, r1 = self.first + i0, self.first + i1
            sky = ~ground[r0:r1]
            self.bands.append((r0, r1, k, np.ascontiguousarray(xy[r0:r1].astype(np.float32)),
                               sky.astype(np.uint8) if sky.any() else None))

    def set_texture(self, texture: np.ndarray, levels: int = 6) -> None:
        """Replace the ground texture; rebuilds the pyramid."""
        self.pyramid = texture_pyramid(texture, levels)
        self.ground_rgb = tuple(int(v) for v in texture[0, 0])

    def render(self, x: float, y: float, yaw: float) -> np.ndarray:
        """The delivered frame's geometry seen from pose ``(x, y, yaw)`` (RGB uint8, before snow and sensor)."""
        f = self.frame
        if self._sky is None or tuple(self._sky[0, 0]) != tuple(self.sky_rgb):
            self._sky = np.empty((self.lens.height, self.lens.width, 3), np.uint8)
            self._sky[:] = self.sky_rgb
        out = self._sky.copy()  # one copy of a sky frame: cheaper than filling the sky rows with a colour
        c, s = math.cos(yaw), math.sin(yaw)
        # car (x, y) -> world: R(yaw) p + (x, y); world -> texture: col = (X - xmin)/t - 1/2, row = (ymax - Y)/t - 1/2
        car_to_tex = np.array([[c, -s, x - f.xmin - 0.5 * f.texel_m], [-s, -c, f.ymax - y - 0.5 * f.texel_m]])
        for r0, r1, k, pts, sky in self.bands:
            m = cv2.transform(pts, car_to_tex / (f.texel_m * 2.0 ** k))  # level k: texel 2^k i sits on level-0 i
            band = out[r0:r1]
            cv2.remap(self.pyramid[k], m, None, cv2.INTER_LINEAR, dst=band, borderMode=cv2.BORDER_CONSTANT,
                      borderValue=self.ground_rgb)
            if sky is not None:
                cv2.copyTo(self._sky[r0:r1], sky, band)
        return out
