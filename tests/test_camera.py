import dataclasses

import cv2
import numpy as np
import pytest

from snowlane.contract.camera import CameraConfig
from snowlane.sim.camera import SKY_RGB, FastRenderer, PyBulletRenderer
from snowlane.sim.texture import town_texture
from snowlane.sim.town import load_town
from snowlane.sim.world import World

MEAN_DIFF_LIMIT = 8.0  # grey levels; measured ~3.6 (README)


def _poses():
    town = load_town("maple")
    lane = max(town.lanes, key=lambda l: l.path.length)
    return [lane.path.at(s) for s in np.linspace(0.5, lane.path.length - 0.5, 5)]


def _paint(img):
    return (img.min(axis=2) > 200).astype(np.uint8)  # white paint on grass-side asphalt


@pytest.mark.parametrize("size", [84, 224])
def test_fast_renderer_agrees_with_pybullet_on_the_same_pose(size):
    tex, frame = town_texture("maple", winter=False)
    cam = CameraConfig(width=size, height=size)
    fast = FastRenderer(cam, tex, frame)
    with World() as world:
        ref = PyBulletRenderer(cam, tex, frame, world.client)
        for pose in _poses():
            a, b = fast.render(*pose), ref.render(*pose)
            rows = slice(fast.sky_rows + size // 10, None)  # ground, away from the horizon
            diff = np.abs(a[rows].astype(int) - b[rows].astype(int)).mean()
            assert diff < MEAN_DIFF_LIMIT
            pa, pb_ = _paint(a[rows]), _paint(b[rows])
            assert pa.sum() > 20 and pb_.sum() > 20
            grow = np.ones((3, 3), np.uint8)
            # lane paint in the same places, to within a pixel
            assert (pa & cv2.dilate(pb_, grow)).sum() / pa.sum() > 0.9
            assert (pb_ & cv2.dilate(pa, grow)).sum() / pb_.sum() > 0.9


def test_sky_above_the_horizon():
    tex, frame = town_texture("maple")
    r = FastRenderer(CameraConfig(), tex, frame)
    img = r.render(*_poses()[0])
    assert r.sky_rows > 0
    assert (img[: r.sky_rows] == SKY_RGB).all()
    assert not (img[r.sky_rows + 5:] == SKY_RGB).all()


def test_pyramid_prefilter_is_closer_to_a_supersampled_image_than_plain_warping():
    tex, frame = town_texture("maple")
    cam = CameraConfig(width=84, height=84)
    pose = _poses()[1]
    filtered = FastRenderer(cam, tex, frame).render(*pose)
    plain = FastRenderer(cam, tex, frame, levels=1).render(*pose)
    big = FastRenderer(dataclasses.replace(cam, width=672, height=672), tex, frame, levels=1).render(*pose)
    truth = cv2.resize(big, (84, 84), interpolation=cv2.INTER_AREA).astype(int)
    sky = FastRenderer(cam, tex, frame).sky_rows
    far = slice(sky + 1, sky + 12)  # the distant rows where markings would alias
    err_filtered = np.abs(filtered[far].astype(int) - truth[far]).mean()
    err_plain = np.abs(plain[far].astype(int) - truth[far]).mean()
    assert err_filtered < 0.8 * err_plain


def test_bad_resolution_is_named():
    tex, frame = town_texture("maple")
    with pytest.raises(ValueError, match="resolution"):
        FastRenderer(CameraConfig(width=0), tex, frame)
    with pytest.raises(ValueError, match="hfov"):
        CameraConfig(hfov_deg=200).validate()
