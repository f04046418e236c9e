"""The car's front camera and two renderers behind one interface.

* :class:`FastRenderer` warps the top-down road texture with the ground-plane
  homography of the camera (the road is flat), one warp per mip level of a Gaussian
  pyramid so distant markings are pre-filtered instead of aliasing.
* :class:`PyBulletRenderer` is the reference: PyBullet's TinyRenderer looking at a
  textured ground quad (and at the car and any other body in the world).

Both use the same pinhole model built from :class:`CameraConfig`.
"""

from __future__ import annotations

import math
import os
import tempfile
from typing import Protocol

import cv2
import numpy as np

from snowlane.contract.camera import CameraConfig
from snowlane.sim.bullet import pb
from snowlane.sim.texture import TextureFrame

SKY_RGB = (176, 188, 204)


class GroundHomography:
    """:meth:`CameraConfig.ground_homography` with the pose-independent part precomputed.

    For ground points, camera = R0 (Rz(-yaw) ([X, Y] - [x, y]), 0) - R0 e_c, with R0 the
    camera rotation and e_c the lens position in the car frame, so
    H = [M Rz | b - M Rz [x, y]] with M = K R0[:, :2] and b = -K R0 e_c fixed.
    """

    def __init__(self, camera: CameraConfig):
        rot, eye = camera.world_to_camera(0.0, 0.0, 0.0)
        k = camera.intrinsics()
        self.m = k @ rot[:, :2]
        self.b = -(k @ rot @ eye)

    def __call__(self, x: float, y: float, yaw: float) -> np.ndarray:
        c, s = math.cos(yaw), math.sin(yaw)
        rz = np.array([[c, s], [-s, c]])  # world offsets -> car frame
        mr = self.m @ rz
        return np.concatenate([mr, (self.b - mr @ np.array([x, y]))[:, None]], axis=1)

def texture_pyramid(texture: np.ndarray, levels: int = 6) -> list[np.ndarray]:
    """The texture and up to ``levels - 1`` Gaussian ``pyrDown`` levels of it (none under 16 texels)."""
    pyr = [np.ascontiguousarray(texture)]
    for _ in range(levels - 1):
        if min(pyr[-1].shape[:2]) < 16:
            break
        pyr.append(cv2.pyrDown(pyr[-1]))
    return pyr


def level_bands(texels_per_px: np.ndarray, levels: int) -> list[tuple[int, int, int]]:
    """Bands ``(row0, row1, level)`` of image rows sharing a pyramid level, from each row's ground footprint
    in texels per pixel (rows ordered away from the horizon): the level whose texels match the footprint,
    slivers under 4 rows joined to the blurrier band above them, and levels that never rise towards the car."""
    with np.errstate(divide="ignore", invalid="ignore"):
        lvl = np.round(np.log2(np.maximum(texels_per_px, 1.0))).astype(int)
    lvl = np.clip(lvl, 0, levels - 1)
    for i in range(len(lvl) - 1, 0, -1):
        run = int(np.count_nonzero(lvl == lvl[i]))
        if run < 4 and lvl[i] < lvl.max():
            lvl[lvl == lvl[i]] = lvl[i] + 1
    lvl = np.maximum.accumulate(lvl[::-1])[::-1]
    bands, start = [], 0
    for i in range(1, len(lvl) + 1):
        if i == len(lvl) or lvl[i] != lvl[i - 1]:
            bands.append((start, i, int(lvl[i - 1])))
            start = i
    return bands


class Renderer(Protocol):
    camera: CameraConfig

    def render(self, x: float, y: float, yaw: float) -> np.ndarray:
        """RGB uint8 image (H, W, 3) seen from the car at pose ``(x, y, yaw)``."""


class FastRenderer:
    """Ground-plane homography of a pre-filtered texture pyramid (see module doc)."""

    def __init__(self, camera: CameraConfig, texture: np.ndarray, frame: TextureFrame, levels: int = 6):
        camera.validate()
        self.camera = camera
        self.frame = frame
        self.sky_rgb = SKY_RGB
        self._sky = None
        self.set_texture(texture, levels)
        rng = camera.row_ground_range()
        self.sky_rows = int(np.count_nonzero(~(rng < camera.far_m)))  # leading rows beyond far_m
        if np.any(~(rng[self.sky_rows:] < camera.far_m)):
            raise ValueError("camera has ground rows beyond far_m below the horizon (roll?)")
        footprint = camera.row_ground_depth()[self.sky_rows:] / camera.fx  # m per pixel, lateral
        self.homography = GroundHomography(camera)
        tex_from_world = frame.world_from_pixel()
        self.bands = []  # (row0, row1, level, matrix right of H, matrix left of H)
        for i0, i1, k in level_bands(footprint / frame.texel_m, len(self.pyramid)):
            r0 = self.sky_rows + i0
            scale = np.diag([2.0 ** k, 2.0 ** k, 1.0])  # pyrDown pixel i sits on level-0 pixel 2i
            shift = np.array([[1, 0, 0], [0, 1, -r0], [0, 0, 1.0]])
            self.bands.append((r0, self.sky_rows + i1, k, tex_from_world @ scale, shift))

    def set_texture(self, texture: np.ndarray, levels: int = 6) -> None:
        """Replace the ground texture (e.g. per-episode snow cover); rebuilds the pyramid."""
        self.pyramid = texture_pyramid(texture, levels)
        self.ground_rgb = tuple(int(v) for v in texture[0, 0])

    def render(self, x: float, y: float, yaw: float) -> np.ndarray:
        cam = self.camera
        out = np.empty((cam.height, cam.width, 3), np.uint8)
        if self._sky is None or tuple(self._sky[0, 0]) != tuple(self.sky_rgb):
            self._sky = np.empty((self.sky_rows, cam.width, 3), np.uint8)
            self._sky[:] = self.sky_rgb
        out[:self.sky_rows] = self._sky  # a copy of sky rows: cheaper than filling them with a colour
        h = self.homography(x, y, yaw)
        for r0, r1, k, right, left in self.bands:
            m = left @ h @ right
            out[r0:r1] = cv2.warpPerspective(self.pyramid[k], m, (cam.width, r1 - r0), flags=cv2.INTER_LINEAR,
                                             borderMode=cv2.BORDER_CONSTANT, borderValue=self.ground_rgb)
        return out


class PyBulletRenderer:
    """PyBullet's TinyRenderer on a textured ground quad in an existing client."""

    def __init__(self, camera: CameraConfig, texture: np.ndarray, frame: TextureFrame, client: int):
        camera.validate()
        self.camera = camera
        self.client = client
        self.frame = frame
        rows, cols = frame.shape
        x0, y1 = frame.xmin, frame.ymax
        x1, y0 = x0 + cols * frame.texel_m, y1 - rows * frame.texel_m
        verts = [[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]]
        uvs = [[0, 0], [1, 0], [1, 1], [0, 1]]
        vis = pb.createVisualShape(pb.GEOM_MESH, vertices=verts, indices=[0, 1, 2, 0, 2, 3], uvs=uvs,
                                   normals=[[0, 0, 1]] * 4, physicsClientId=client)
        self.body = pb.createMultiBody(0, -1, vis, basePosition=[0, 0, 0.0005], physicsClientId=client)
        self.set_texture(texture)
        self.proj = pb.computeProjectionMatrixFOV(camera.vfov_deg, camera.width / camera.height, 0.01,
                                                  camera.far_m * 3, physicsClientId=client)

    def set_texture(self, texture: np.ndarray) -> None:
        fd, path = tempfile.mkstemp(suffix=".png", prefix="snowlane_tex_")
        os.close(fd)
        try:
            # with the quad's UVs above, image row 0 lands on the world's ymax edge (as in TextureFrame)
            cv2.imwrite(path, cv2.cvtColor(texture, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1])
            tex = pb.loadTexture(path, physicsClientId=self.client)
        finally:
            os.unlink(path)
        pb.changeVisualShape(self.body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1],
                             physicsClientId=self.client)

    def render(self, x: float, y: float, yaw: float) -> np.ndarray:
        cam = self.camera
        eye, fwd, up = cam.pose(x, y, yaw)
        view = pb.computeViewMatrix(eye.tolist(), (eye + fwd).tolist(), up.tolist(), physicsClientId=self.client)
        _, _, rgba, _, _ = pb.getCameraImage(cam.width, cam.height, view, self.proj,
                                             renderer=pb.ER_TINY_RENDERER, lightDirection=[0, 0, 1],
                                             lightAmbientCoeff=1.0, lightDiffuseCoeff=0.0,
                                             lightSpecularCoeff=0.0, shadow=0, physicsClientId=self.client)
        img = np.reshape(np.asarray(rgba, np.uint8), (cam.height, cam.width, 4))[..., :3]
        return np.ascontiguousarray(img)
