import json
import subprocess
import sys

import cv2
import pytest

from snowlane.cli import main


def test_drive_writes_a_picture_and_reports_rmse(tmp_path, capsys):
    assert main(["drive", "--max-steps", "40", "--out", str(tmp_path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["steps"] == 40 and 0 <= summary["rmse_m"] < 0.2
    assert summary["nrmse"] == pytest.approx(summary["rmse_m"] / 0.4, rel=1e-2)
    img = cv2.imread(str(tmp_path / "drive.png"))
    assert img is not None and img.shape[0] >= 400 and img.std() > 10
    assert json.loads((tmp_path / "summary.json").read_text())["config"]["max_steps"] == 40


def test_bench_env_prints_the_documented_json(capsys):
    assert main(["bench", "env", "--seconds", "0.2", "--renders", "3", "--frames", "10", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["state_steps_per_s"] > 0 and out["image_steps_per_s"] > 0
    assert out["reality"] == "jetracer-tatami" and out["reality_frame_ms"] > 0 and out["plain_frame_ms"] > 0
    assert out["reality_frame_ratio"] == pytest.approx(out["reality_frame_ms"] / out["plain_frame_ms"], rel=1e-2)
    for key in ("fast_renderer_ms", "pybullet_renderer_ms"):
        assert set(out[key]) == {"84x84", "224x224"} and all(v > 0 for v in out[key].values())


def test_towns_figure(tmp_path):
    out = tmp_path / "towns.png"
    assert main(["towns", "--out", str(out)]) == 0
    assert cv2.imread(str(out)) is not None


@pytest.mark.parametrize("args, match", [
    (["drive", "--friction", "-1", "--max-steps", "5"], "friction must be a positive number"),
    (["drive", "--town", "nowhere", "--max-steps", "5"], "unknown town 'nowhere'"),
    (["drive", "--controller", "mpc"], "unknown controller 'mpc'"),
])
def test_bad_arguments_give_a_clear_error(args, match, capsys, tmp_path):
    assert main(args + ["--out", str(tmp_path)]) == 2
    assert match in capsys.readouterr().err


@pytest.mark.slow
def test_console_script_runs():
    res = subprocess.run([sys.executable, "-m", "snowlane.cli", "drive", "--friction", "abc"],
                         capture_output=True, text=True)
    assert res.returncode == 2 and "invalid float value" in res.stderr
