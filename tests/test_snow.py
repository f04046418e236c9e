import dataclasses

import numpy as np
import pytest

from snowlane.contract.camera import CameraConfig
from snowlane.sim.env import LaneKeepingEnv
from snowlane.sim.route import random_route
from snowlane.sim.snow import SnowConfig, Snowfall, frame_colours, hide_markers, snow_over, snow_preset, snowier
from snowlane.sim.texture import LINE_RGB, town_texture
from snowlane.sim.town import load_town


def _grey(size=84):
    img = np.full((size, size, 3), 90, np.uint8)
    return img


def test_snowfall_is_seeded_and_moves():
    cam = CameraConfig()
    cfg = snow_preset("heavy")
    a, b, c = Snowfall(cfg, cam, 1), Snowfall(cfg, cam, 1), Snowfall(cfg, cam, 2)
    img = _grey()
    assert np.array_equal(a.apply(img, 5), b.apply(img, 5))
    assert not np.array_equal(a.apply(img, 5), c.apply(img, 5))
    assert not np.array_equal(a.apply(img, 5), a.apply(img, 6))  # flakes fall between frames


def test_heavier_snow_whitens_more_of_the_image():
    cam = CameraConfig()
    img = _grey()
    bright = {lvl: (Snowfall(snow_preset(lvl), cam, 3).apply(img, 0).min(axis=2) > 150).mean()
              for lvl in ("none", "light", "heavy")}
    assert bright["none"] == 0.0 < bright["light"] < bright["heavy"] < 0.5


def test_haze_pulls_distant_rows_towards_the_airlight():
    cam = CameraConfig()
    cfg = SnowConfig(haze_beta=0.3)
    out = Snowfall(cfg, cam, 0).apply(_grey(), 0).astype(int)
    near, far = out[-1].mean(), out[cam.height // 2 - 5].mean()
    assert 90 <= near < far < np.mean(cfg.haze_rgb)


def test_flake_count_does_not_grow_with_resolution():
    cfg = snow_preset("heavy")
    cover = [(Snowfall(cfg, CameraConfig(width=s, height=s), 4).apply(_grey(s), 0).min(axis=2) > 150).mean()
             for s in (84, 224)]
    assert cover[1] == pytest.approx(cover[0], rel=0.5)


def test_hidden_markers_remove_paint_along_the_route():
    town = load_town("maple")
    route = random_route(town, np.random.default_rng(0))
    base, frame = town_texture("maple")
    tex = base.copy()
    cfg = dataclasses.replace(snow_preset("none"), hidden_markers=2)
    removed = hide_markers(tex, frame, route, town, cfg, np.random.default_rng(1))
    assert len(removed) == 2 and all(r["side"] in ("left", "right", "both") for r in removed)
    def paint(im):
        return (np.abs(im.astype(int) - LINE_RGB).sum(axis=2) < 30).sum()
    assert paint(tex) < paint(base)


def test_clean_and_snowy_frames_of_the_same_step():
    env = LaneKeepingEnv(observation="image", snow="heavy")
    env.reset(seed=11)
    for _ in range(5):
        env.step(np.array([0.0, 0.3]))
    clean, snowy = env.camera_image(snowy=False), env.camera_image(snowy=True)
    assert np.array_equal(clean, env.renderer().render(env.state.x, env.state.y, env.state.yaw))
    assert not np.array_equal(clean, snowy)
    assert snowy.astype(int).mean() > clean.astype(int).mean()  # flakes and haze brighten
    env.close()


def test_bad_snow_config_is_named():
    with pytest.raises(ValueError, match="unknown snow level 'blizzard'"):
        snow_preset("blizzard")
    with pytest.raises(ValueError, match="hidden_markers"):
        SnowConfig(hidden_markers=3).validate()


def _road_frame(size=224):
    """A frame of the twin's camera: grey-blue sky above the horizon, brown ground, a white stripe on it."""
    cam = CameraConfig(width=size, height=size)
    img = np.empty((size, size, 3), np.uint8)
    ground = np.isfinite(cam.row_ground_depth())
    img[~ground] = (150, 170, 200)
    img[ground] = (120, 100, 60)
    img[ground, size // 2 - 6: size // 2 + 6] = (240, 240, 235)
    return img, ground


def test_frame_colours_are_the_grounds_whitest_pixels_and_the_sky():
    img, _ = _road_frame()
    snow, sky = frame_colours(img, CameraConfig(width=224, height=224))
    assert np.allclose(snow, (240, 240, 235)) and np.allclose(sky, (150, 170, 200))


def test_snow_laid_over_a_frame_covers_the_ground_and_not_the_sky():
    """Cover only (no flakes, no haze): the ground whitens towards the frame's own snow colour, the sky stays; the
    same seed lays the same snow; no strength lays none."""
    img, ground = _road_frame()
    cover = SnowConfig(cover=0.5, drifts=20)
    a = snow_over(img, cover, np.random.default_rng(1))
    assert np.array_equal(a, snow_over(img, cover, np.random.default_rng(1)))
    assert not np.array_equal(a, snow_over(img, cover, np.random.default_rng(2)))
    assert np.array_equal(a[~ground], img[~ground])
    brown = np.array([120.0, 100.0, 60.0])
    now = a[ground].astype(float).reshape(-1, 3)
    assert now[:, 2].mean() > brown[2] + 40  # blue rises towards white on a brown road
    near = a[-20:].astype(float)[..., 2].mean(axis=1)
    assert np.all(near > brown[2] + 20)  # the cover reaches the bottom of the frame (the car's bonnet)
    assert np.array_equal(snow_over(img, snowier(snow_preset("heavy"), 0.0), np.random.default_rng(1)), img)


def test_snow_laid_over_a_frame_whitens_more_with_strength():
    img, ground = _road_frame()
    heavy = snow_preset("heavy")
    white = [(snow_over(img, snowier(heavy, s), np.random.default_rng(3))[ground].min(axis=-1) > 200).mean()
             for s in (0.0, 0.5, 1.0)]
    assert white[0] < white[1] < white[2]
