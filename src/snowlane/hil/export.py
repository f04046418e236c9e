"""``snowlane export POLICY|perception --onnx DIR``: the car's nets as ONNX files, checked against torch.

Writes ``policy.onnx`` (a learned policy: :mod:`snowlane.agents.onnx_policy`) or ``desnow.onnx`` and
``centerline.onnx`` (:mod:`snowlane.perception.onnx_nets`), and ``manifest.json``: each graph's inputs and
outputs, parameters, GFLOPs per frame, what the frame budget leaves on a Jetson Nano, and the largest
difference between ONNX Runtime and torch on the check frames (camera frames of a recording, or of the
twin in heavy snow when none is given). An export whose difference exceeds 1e-4 is an error.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

NANO_PEAK_GFLOPS = 472.0
"""The Jetson Nano's peak fp16 throughput (NVIDIA's figure, a multiply-add counted as two operations, as the
FLOP counts here do). Sustained convolution throughput is commonly a quarter to a half of the peak."""
TOLERANCE = 1e-4


@dataclass(frozen=True)
class ExportConfig:
    """Arguments of ``snowlane export``."""

    target: str = "perception"
    """'perception' (desnowing net + centreline DCNN) or a learned policy (ddpg, ar-ddpg, ar-rdpg, ar-cadpg, a checkpoint)."""
    onnx: str = ""
    """Output folder."""
    frames: str = ""
    """A recording (session .mcap or its folder) whose camera frames check the export (default: twin frames)."""
    centerline_weights: str = ""
    """Centreline DCNN weights to export (default: the shipped ones)."""
    check_frames: int = 60
    """Frames (or policy steps) compared between torch and ONNX Runtime."""

    def validate(self) -> None:
        if not self.onnx:
            raise ValueError("--onnx DIR is required: the folder the ONNX files go into")
        if self.check_frames < 1:
            raise ValueError(f"check_frames must be >= 1, got {self.check_frames}")


def _frames(cfg: ExportConfig, size: int) -> list[np.ndarray]:
    """Camera frames (H, W, 3) uint8: from the recording, else rendered in the twin (alder, heavy snow)."""
    if cfg.frames:
        from snowlane.logs.reader import read_session

        s = read_session(cfg.frames)
        out = [f for e in s.episodes if e.frames is not None for f in e.frames][: cfg.check_frames]
        if not out:
            raise ValueError(f"{cfg.frames}: the recording holds no camera frames")
        return out
    from snowlane.sim.bench import lane_follower
    from snowlane.sim.env import LaneKeepingEnv

    env = LaneKeepingEnv(observation="state", town="alder", snow="heavy", width=size, height=size)
    obs, _ = env.reset(seed=0)
    out = []
    for _ in range(cfg.check_frames):
        obs, *_ = env.step(lane_follower(obs))
        out.append(env.camera_image(snowy=True))
    env.close()
    return out


def _io(session) -> dict:
    return {"inputs": [{"name": i.name, "shape": i.shape, "type": i.type} for i in session.get_inputs()],
            "outputs": [{"name": o.name, "shape": o.shape, "type": o.type} for o in session.get_outputs()]}


def _budget(gflops: float) -> dict:
    """A frame's compute at the Nano's fp16 peak and at a quarter of it, against the 33 ms frame."""
    peak_ms = gflops / NANO_PEAK_GFLOPS * 1e3
    return {"gflops": gflops, "nano_ms_at_peak": peak_ms, "nano_ms_at_quarter_peak": 4 * peak_ms,
            "frame_ms": 1000 / 30}


def _export_perception(cfg: ExportConfig, out: Path) -> dict:
    from snowlane.contract.engine import ort_session
    from snowlane.perception.desnow import flops
    from snowlane.perception.onnx_nets import export_centerline_onnx, export_desnow_onnx
    from snowlane.perception.pipeline import PerceptionPipeline

    ref = PerceptionPipeline(centerline_weights=cfg.centerline_weights, threads=1)
    h, w = ref.input_hw
    files = {"desnow.onnx": export_desnow_onnx(ref.desnow, h, w), "centerline.onnx": export_centerline_onnx(ref.dcnn)}
    for name, data in files.items():
        (out / name).write_bytes(data)
    onnx_pipe = PerceptionPipeline(centerline_weights=cfg.centerline_weights, threads=1, engine="onnx")
    coef_diff, level_diff = 0.0, 0
    for im in _frames(cfg, 224):
        a, b = ref(im), onnx_pipe(im)
        coef_diff = max(coef_diff, float(np.abs(a.coefficients - b.coefficients).max()))
        level_diff = max(level_diff, int(np.abs(a.desnowed.astype(int) - b.desnowed.astype(int)).max()))
    if coef_diff > TOLERANCE:
        raise RuntimeError(f"ONNX Runtime and torch differ by {coef_diff:.2e} on c0..c3 (tolerance {TOLERANCE})")
    nets = {}
    for name, net in (("desnow.onnx", ref.desnow), ("centerline.onnx", ref.dcnn)):
        gf = flops(net, h) / 1e9
        nets[name] = {**_io(ort_session(files[name])), "parameters": sum(p.numel() for p in net.parameters()),
                      **_budget(gf), "trtexec": f"trtexec --onnx={name} --fp16 --saveEngine={name[:-5]}.plan"}
    return {"target": "perception", "input_hw": [h, w], "nets": nets, "check_frames": cfg.check_frames,
            "max_abs_diff": {"coefficients_m": coef_diff, "desnowed_levels": level_diff},
            "note": "desnowed_levels: 8-bit levels of the desnowed frame (rounding at .5 can differ by one)"}


def _export_policy(cfg: ExportConfig, out: Path) -> dict:
    from snowlane.agents.networks import conv_flops
    from snowlane.agents.onnx_policy import OnnxPolicy, export_policy_onnx
    from snowlane.agents.registry import load_policy
    from snowlane.sim.env import LaneKeepingEnv

    policy = load_policy(cfg.target)
    data = export_policy_onnx(policy.agent)
    (out / "policy.onnx").write_bytes(data)
    fast = OnnxPolicy(policy, data)
    mode = policy.observation if policy.observation in ("state", "image") else "state"
    env = LaneKeepingEnv(observation=mode, town="alder", snow="heavy", width=policy.image_size,
                         height=policy.image_size)
    obs, _ = env.reset(seed=0)
    diff = 0.0
    for k in range(cfg.check_frames):  # closed loop on the torch policy; the ONNX one sees the same observations
        a, b = policy(obs), fast(obs)
        diff = max(diff, float(np.abs(a - b).max()))
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc:
            obs, _ = env.reset(seed=k + 1)
            policy.reset()
            fast.reset()
    env.close()
    if diff > TOLERANCE:
        raise RuntimeError(f"ONNX Runtime and torch actions differ by {diff:.2e} (tolerance {TOLERANCE})")
    enc = policy.agent.nets["encoder"]
    gf = (conv_flops(enc, policy.agent.spec.image_shape) if policy.agent.spec.image_shape else 0) / 1e9
    mlp = sum(2 * p.numel() for n in ("encoder", "actor") for p in policy.agent.nets[n].parameters() if p.ndim == 2)
    gf = gf or mlp / 1e9
    return {"target": cfg.target, "algo": policy.agent.cfg.algo, "observation": policy.observation,
            "action_history": policy.agent.cfg.action_history,  # past commands at the vector's end, newest first
            "nets": {"policy.onnx": {**_io(fast.session), **_budget(gf),
                                     "trtexec": "trtexec --onnx=policy.onnx --fp16 --saveEngine=policy.plan"}},
            "check_steps": cfg.check_frames, "max_abs_diff": {"action": diff}}


def export_onnx(cfg: ExportConfig) -> dict:
    cfg.validate()
    out = Path(cfg.onnx)
    out.mkdir(parents=True, exist_ok=True)
    manifest = _export_perception(cfg, out) if cfg.target == "perception" else _export_policy(cfg, out)
    manifest["tolerance"] = TOLERANCE
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    manifest["folder"] = str(out)
    return manifest


def format_export(m: dict) -> str:
    lines = [f"{m['target']} -> {m['folder']} (max |ONNX Runtime - torch|: "
             + ", ".join(f"{k} {v:.2g}" for k, v in m["max_abs_diff"].items()) + f"; tolerance {m['tolerance']:g})"]
    for name, n in m["nets"].items():
        work = f"{n['gflops']:.3f} GFLOPs" if n["gflops"] >= 0.01 else f"{n['gflops'] * 1e3:.3f} MFLOPs"
        lines.append(f"  {name}: {work} a frame, on a Nano {n['nano_ms_at_peak']:.3f} ms at fp16 peak / "
                     f"{n['nano_ms_at_quarter_peak']:.3f} ms at a quarter of it (frame: 33.3 ms); {n['trtexec']}")
    return "\n".join(lines)
