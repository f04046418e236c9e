"""Camera calibration from emulated checkerboard photos, and rectification to the twin's camera."""

import json

import cv2
import numpy as np
import pytest
from scipy.optimize import least_squares

from snowlane.cli import main
from snowlane.perception.rectify import Board, CameraCalibration, FloorBoard, Rectifier, calibrate, calibrate_folder, nominal_camera
from snowlane.sim.calibration_views import CaptureConfig, board_views, capture, floor_view
from snowlane.sim.lens import camera_to_car, pixel_rays
from snowlane.sim.reality import CameraProfile, load_profile

SIZE = 224


def true_pixels(profile: CameraProfile, car_pts: np.ndarray) -> np.ndarray:
    """Where the emulated lens images car-frame points (solved through its ray model)."""
    R, eye = camera_to_car(profile)
    cam = (car_pts - eye) @ R
    xy = cam[:, :2] / cam[:, 2:3]
    out = []
    for k in range(len(xy)):
        f = lambda p, k=k: pixel_rays(profile, SIZE, SIZE, np.array(p[0]), np.array(p[1]))[:2] - xy[k]  # noqa: E731
        out.append(least_squares(f, [SIZE / 2, SIZE * 0.7]).x)
    return np.array(out)


@pytest.fixture(scope="module")
def tatami_calibration(tmp_path_factory):
    out = tmp_path_factory.mktemp("cam")
    capture(CaptureConfig(reality="jetracer-tatami", out=str(out), seed=3))
    return calibrate_folder(out), CameraCalibration.load(out / "camera.json"), out


def test_calibration_places_the_floor_where_the_real_lens_sees_it(tatami_calibration):
    rep, cal, _ = tatami_calibration
    prof = load_profile("jetracer-tatami").camera
    assert rep["views_used"] >= 10 and rep["rms_px"] < 0.5
    gx, gy = np.meshgrid(np.linspace(0.25, 1.5, 6), np.linspace(-0.25, 0.25, 5))  # a lane and a half
    ground = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    rvec, _ = cv2.Rodrigues(np.asarray(cal.R))
    est, _ = cv2.projectPoints(ground, rvec, np.asarray(cal.t), np.asarray(cal.K), np.asarray(cal.dist))
    err = np.linalg.norm(est.reshape(-1, 2) - true_pixels(prof, ground), axis=1)
    assert err.mean() < 1.5 and err.max() < 3.0  # pixels of a 224 px frame, floor from 0.25 to 1.5 m ahead
    m = cal.mount()
    assert abs(m["mount_height_m"] - prof.mount_height_m) < 0.01
    assert abs(m["pitch_deg"] - prof.pitch_deg) < 1.5
    assert abs(cal.hfov_deg() - prof.hfov_deg) < 3.0


def test_rectified_floor_looks_as_the_twin_camera_sees_it(tatami_calibration):
    _, cal, _ = tatami_calibration
    floor = FloorBoard(Board(7, 4, 0.06), (0.3, 0.2))
    real = floor_view(load_profile("jetracer-tatami").camera, SIZE, SIZE, floor, placement_error=(0, 0))
    twin = floor_view(CameraProfile(), SIZE, SIZE, floor, placement_error=(0, 0))  # the neutral camera is the twin's
    rect = Rectifier(cal, nominal_camera(SIZE, SIZE))
    seen = rect(real)
    ground = rect.valid.copy()
    ground[: SIZE // 2] = False  # the floor part of the frame
    before = np.abs(real.astype(float) - twin)[ground].mean()
    after = np.abs(seen.astype(float) - twin)[ground].mean()
    assert after < 0.35 * before, (before, after)


def test_a_neutral_camera_rectifies_to_itself():
    views = board_views(CameraProfile(), SIZE, SIZE, n=30, seed=1)
    cal, _ = calibrate(views, floor_view(CameraProfile(), SIZE, SIZE, seed=1, placement_error=(0, 0)))
    img = floor_view(CameraProfile(), SIZE, SIZE, FloorBoard(Board(7, 4, 0.06), (0.3, 0.2)), placement_error=(0, 0))
    rect = Rectifier(cal, nominal_camera(SIZE, SIZE))
    out = rect(img)
    assert rect.valid[SIZE // 2:].mean() > 0.95
    assert np.abs(out.astype(float) - img)[SIZE // 2:].mean() < 6.0


def test_a_scaled_calibration_rectifies_smaller_frames_alike(tatami_calibration):
    _, cal, _ = tatami_calibration
    img = floor_view(load_profile("jetracer-tatami").camera, SIZE, SIZE, FloorBoard(Board(7, 4, 0.06), (0.3, 0.2)))
    full = Rectifier(cal, nominal_camera(SIZE, SIZE))(img)
    half = Rectifier(cal.scaled(112, 112), nominal_camera(112, 112))(cv2.resize(img, (112, 112), interpolation=cv2.INTER_AREA))
    ref = cv2.resize(full, (112, 112), interpolation=cv2.INTER_AREA)
    assert np.abs(half.astype(float) - ref)[56:].mean() < 8.0


def test_the_pipeline_rectifies_when_given_a_calibration(tatami_calibration):
    from snowlane.perception.pipeline import PerceptionPipeline

    _, _, folder = tatami_calibration
    img = floor_view(load_profile("jetracer-tatami").camera, SIZE, SIZE, FloorBoard(Board(7, 4, 0.06), (0.3, 0.2)))
    plain = PerceptionPipeline(desnow=False)(img)
    seen = PerceptionPipeline(desnow=False, camera_calibration=folder / "camera.json")(img)
    assert plain.rectified is None and seen.rectified.shape == img.shape
    assert np.abs(seen.rectified.astype(float) - img).mean() > 5.0


def test_bad_calibration_inputs_say_what_to_do(tmp_path, tatami_calibration, capsys):
    with pytest.raises(ValueError, match="board.json is missing"):
        calibrate_folder(tmp_path)
    _, _, folder = tatami_calibration
    few = tmp_path / "few"
    few.mkdir()
    (few / "board.json").write_text((folder / "board.json").read_text())
    for p in sorted(folder.glob("view-*.png"))[:3]:
        (few / p.name).write_bytes(p.read_bytes())
    (few / "floor.png").write_bytes((folder / "floor.png").read_bytes())
    with pytest.raises(ValueError, match="at least 8 are needed"):
        calibrate_folder(few)
    for p in sorted(folder.glob("view-*.png")):
        (few / p.name).write_bytes(p.read_bytes())
    cv2.imwrite(str(few / "floor.png"), np.full((SIZE, SIZE, 3), 128, np.uint8))
    with pytest.raises(ValueError, match="floor board .* was not found"):
        calibrate_folder(few)
    (tmp_path / "x.json").write_text(json.dumps({"kind": "something else"}))
    with pytest.raises(ValueError, match="not a snowlane camera calibration"):
        CameraCalibration.load(tmp_path / "x.json")
    (tmp_path / "bad.json").write_text(json.dumps({"board": {"cols": 5, "rows": 5, "square_m": 0.02}, "floor": {}}))
    assert main(["camera", "calibrate", str(tmp_path), "--out", str(tmp_path / "c.json")]) == 2
    assert "board.json is missing" in capsys.readouterr().err
