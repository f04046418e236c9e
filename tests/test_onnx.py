"""The car's nets as ONNX graphs run by ONNX Runtime: the same answers as torch (max |diff| <= 1e-4)."""

import json

import numpy as np
import pytest

from snowlane.agents.classical import Stanley
from snowlane.agents.onnx_policy import OnnxPolicy
from snowlane.agents.registry import load_policy, make_policy
from snowlane.cli import main
from snowlane.eval.rollout import run_episode
from snowlane.hil.export import ExportConfig, export_onnx
from snowlane.logs.recording import RolloutRecorder, session_metadata
from snowlane.perception.pipeline import PerceptionPipeline
from snowlane.sim.env import LaneKeepingEnv


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    folder = tmp_path_factory.mktemp("rec")
    env = LaneKeepingEnv(width=224, height=224, town="alder", snow="heavy")
    rec = RolloutRecorder(folder, "session", session_metadata({"town": "alder"}, "stanley", 5))
    run_episode(env, Stanley(), seed=5, max_steps=40, recorder=rec)
    rec.close()
    return folder / "session.mcap"


@pytest.mark.parametrize("name", ["ddpg", "ar-ddpg", "ar-rdpg", "ar-cadpg"])
def test_each_shipped_policy_runs_the_same_in_onnx_runtime(name):
    torch_policy = load_policy(name)
    fast = OnnxPolicy(torch_policy)
    assert make_policy(name, "onnx").__class__ is OnnxPolicy
    mode = torch_policy.observation if torch_policy.observation in ("state", "image") else "state"
    env = LaneKeepingEnv(observation=mode, town="alder", snow="heavy", width=torch_policy.image_size,
                         height=torch_policy.image_size)
    obs, _ = env.reset(seed=11)
    worst = 0.0
    for k in range(40):
        a, b = torch_policy(obs), fast(obs)
        worst = max(worst, float(np.abs(a - b).max()))
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc:
            obs, _ = env.reset(seed=12 + k)
            torch_policy.reset()
            fast.reset()
    env.close()
    assert worst <= 1e-4
    if name == "ar-rdpg":  # the recurrent state is an explicit input and output
        assert {"state_in"} <= set(fast.inputs) and "state_out" in fast.outputs
        assert np.abs(fast.state[0]).sum() > 0  # carried between steps, not reset to zeros
    if name == "ar-cadpg":
        att = fast.attention_map()
        assert att is not None and att.shape == torch_policy.attention_map().shape
        assert np.allclose(att, torch_policy.attention_map(), atol=1e-4)


def test_the_perception_export_matches_torch_on_recorded_frames(recording, tmp_path):
    m = export_onnx(ExportConfig(target="perception", onnx=str(tmp_path / "onnx"), frames=str(recording),
                                 check_frames=40))
    assert (tmp_path / "onnx" / "desnow.onnx").stat().st_size > 0 and (tmp_path / "onnx" / "centerline.onnx").exists()
    assert m["max_abs_diff"]["coefficients_m"] <= 1e-4 and m["max_abs_diff"]["desnowed_levels"] <= 1
    assert m["nets"]["desnow.onnx"]["gflops"] > m["nets"]["centerline.onnx"]["gflops"] > 0
    on_disk = json.loads((tmp_path / "onnx" / "manifest.json").read_text())
    assert on_disk["nets"]["centerline.onnx"]["inputs"][0]["type"] == "tensor(uint8)"
    torch_pipe, onnx_pipe = PerceptionPipeline(desnow=False), PerceptionPipeline(desnow=False, engine="onnx")
    frame = np.random.default_rng(0).integers(0, 256, (224, 224, 3), dtype=np.uint8)
    assert np.abs(torch_pipe(frame).coefficients - onnx_pipe(frame).coefficients).max() <= 1e-4


def test_export_command_writes_a_policy_with_its_manifest(tmp_path, capsys):
    assert main(["export", "ar-rdpg", "--onnx", str(tmp_path), "--check-frames", "20", "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    names = [i["name"] for i in m["nets"]["policy.onnx"]["inputs"]]
    assert names == ["vector", "state_in"] and m["max_abs_diff"]["action"] <= 1e-4
    assert (tmp_path / "policy.onnx").exists()
    assert main(["export", "stanley", "--onnx", str(tmp_path)]) == 2  # a classical controller has no net
    assert "classical" in capsys.readouterr().err
