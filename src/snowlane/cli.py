"""The ``snowlane`` command: a table of subcommands, each a thin layer over one library function.

Each entry of :data:`COMMANDS` names the config dataclasses its flags come from (one ``--flag``
per field, typed from its default, help from the field's docstring), the function it calls and
how its result is shown. A field that several of a command's configs share (the car id of both
HIL nodes) is one flag given to all of them; a nested config field (the twin's actuators) is
built from its own dataclass's flags.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import json
import math
import os
import re
import shlex
import signal
import sys
import textwrap
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from snowlane.agents.bench import TrainBenchConfig, bench_train
from snowlane.agents.config import ALGORITHMS
from snowlane.agents.curves import plot_training
from snowlane.agents.train import TrainConfig, train
from snowlane.eval.drive import DriveConfig, drive
from snowlane.eval.protocol import EvalConfig, format_table
from snowlane.eval.sweep import SweepConfig, run_sweeps
from snowlane.eval.table import TableConfig, make_table
from snowlane.experiment.transfer import ExperimentConfig, format_experiment, run_experiment, stored_table
from snowlane.hil.bench import HilBenchConfig, bench_hil
from snowlane.hil.car import CarNode, CarNodeConfig
from snowlane.hil.export import ExportConfig, export_onnx, format_export
from snowlane.hil.faults import parse_fault
from snowlane.hil.link import LinkConfig
from snowlane.hil.record import TRANSPORTS, RecordConfig, format_record, record
from snowlane.hil.security import write_secure_setup
from snowlane.hil.session import DemoConfig, SessionConfig, format_summary, run_demo, run_session
from snowlane.hil.twin import TwinConfig
from snowlane.hil.twin_node import TwinNode, TwinNodeConfig
from snowlane.logs.browser import ViewerBenchConfig, bench_viewer
from snowlane.logs.reader import format_info, info
from snowlane.logs.review import review
from snowlane.perception.centerline import CenterlineTrainConfig, train_centerline
from snowlane.perception.desnow import DesnowTrainConfig, train_desnow
from snowlane.perception.evaluate import evaluate_perception, format_perception
from snowlane.perception.rectify import calibrate_folder, format_calibration
from snowlane.sim.bench import EnvBenchConfig, PerceptionBenchConfig, bench_env, bench_perception
from snowlane.sim.calibration_views import CaptureConfig, capture
from snowlane.sim.dataset import DatasetConfig, generate
from snowlane.sim.emulated import ActuatorProfile, T265Profile
from snowlane.sim.reality import format_profile, load_profile, profile_from_dict
from snowlane.sim.reality_figure import RealityFrameConfig, draw_reality_frame
from snowlane.sim.towns_figure import draw_towns
from snowlane.transfer.dataset import format_info as format_data_info
from snowlane.transfer.dataset import info as data_info
from snowlane.transfer.export import export_minari
from snowlane.transfer.finetune import FineTuneConfig, fine_tune, format_fine_tune
from snowlane.transfer.identify import IdentifyConfig, format_identify, run_identify
from snowlane.transfer.perception import PerceptionTuneConfig, fine_tune_perception, format_tune


@dataclass(frozen=True)
class Arg:
    """An argument that is not a config field (a path, a switch)."""

    flags: tuple[str, ...]
    options: dict = dataclasses.field(default_factory=dict)


@dataclass(frozen=True)
class Command:
    help: str
    run: Callable[[Parsed], Any]
    """Called with the parsed arguments; returns what ``show`` prints."""
    configs: tuple[type, ...] = ()
    """Dataclasses whose fields become flags."""
    show: Callable[[Any], str] | None = None
    """Text output (``--json`` prints the result as JSON instead); None: always JSON."""
    args: tuple[Arg, ...] = ()
    positional: tuple[str, ...] = ()
    """Config fields taken as positional arguments instead of flags."""
    set_by_command: tuple[str, ...] = ()
    """Config fields the command fills in itself (no flag)."""
    choices: dict[str, tuple] = dataclasses.field(default_factory=dict)
    """Config fields limited to a few values (argparse checks them)."""


class Parsed:
    """Parsed arguments: ``parsed[Config]`` builds that config; other arguments are attributes."""

    def __init__(self, ns: argparse.Namespace, configs: tuple[type, ...]):
        self.ns, self.configs = ns, configs

    def __getattr__(self, name: str):
        return getattr(self.ns, name)

    def __getitem__(self, cls):
        values = {}
        for f in dataclasses.fields(cls):
            nested = _nested_type(f)
            if nested in self.configs:
                values[f.name] = self[nested]
            elif hasattr(self.ns, f.name):
                values[f.name] = getattr(self.ns, f.name)
        return cls(**values)


def _nested_type(f: dataclasses.Field):
    """The dataclass type of a ``field(default_factory=SomeConfig)`` field, else None."""
    factory = f.default_factory
    return factory if factory is not dataclasses.MISSING and dataclasses.is_dataclass(factory) else None


_ROLE = re.compile(r":(?:func|class|mod|data|meth|attr):`~?(?:[\w.]*\.)?([\w]+)`")
"""A reST cross-reference (``:func:`~a.b.name```) in a docstring; ``--help`` shows its name as plain text."""


def help_text(doc: str) -> str:
    """A field's docstring as ``--help`` shows it: reST roles as their names, ``code`` marks dropped, % escaped."""
    return _ROLE.sub(lambda m: m.group(1), doc).replace("``", "'").strip().replace("%", "%%")


def _field_docs(cls) -> dict[str, str]:
    """Each field's docstring (the string literal under it), for ``--help``."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    return {a.target.id: help_text(str(b.value.value)) for a, b in zip(body, body[1:])
            if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant)}


def _add_config_flags(parser: argparse.ArgumentParser, cmd: Command) -> None:
    seen = set()
    for cls in cmd.configs:
        docs = _field_docs(cls)
        group = parser.add_argument_group(cls.__name__, (cls.__doc__ or "").strip().splitlines()[0])
        for f in dataclasses.fields(cls):
            if f.name in seen or f.name in cmd.set_by_command or f.default is dataclasses.MISSING:
                continue  # shared with an earlier config, filled by the command, or a nested config
            seen.add(f.name)
            help_ = docs.get(f.name, "")
            if f.name in cmd.positional:
                parser.add_argument(f.name, help=help_, choices=cmd.choices.get(f.name))
            elif isinstance(f.default, bool):
                group.add_argument("--" + f.name.replace("_", "-"), action=argparse.BooleanOptionalAction,
                                   default=f.default, dest=f.name, help=help_)
            else:
                kind = type(f.default) if f.default is not None else str
                group.add_argument("--" + f.name.replace("_", "-"), type=kind, default=f.default, dest=f.name,
                                   help=f"{help_} (default: {f.default})")


# ---------------------------------------------------------------------------- what commands print
def _show_drive(s: dict) -> str:
    lines = [f"{s['controller']} in {s['town']} (snow {s['snow']}, mu {s['friction']}, seed {s['seed']}): "
             f"{s['steps']} steps, {s['distance_m']:.1f} of {s['route_length_m']:.1f} m, end: {s['event']}",
             f"lateral RMSE {s['rmse_m']:.4f} m  nRMSE {s['nrmse']:.4f}  sigma {s['std_m']:.4f} m  "
             f"mean speed {s['mean_speed_mps']:.2f} m/s",
             f"picture: {s['picture']}"]
    return "\n".join(lines + [f"recording: {r}   (snowlane review {r})" for r in s["recordings"]])


def _eval(p: Parsed) -> dict:
    from snowlane.experiment.car_eval import evaluate

    res = evaluate(p[EvalConfig])
    if not p.per_route:
        res.pop("per_route")
    return res


def _curves(p: Parsed) -> str:
    missing = [r for r in p.runs if not (Path(r) / "metrics.csv").exists()]
    if missing:
        raise ValueError(f"not training runs (no metrics.csv): {', '.join(missing)}")
    return str(plot_training([Path(r) for r in p.runs], Path(p.out)))


def _review(p: Parsed) -> str:
    def announce(v) -> None:
        if v.shared:
            print(f"warning: the web viewer listens on {p.bind}: anyone who can reach this machine there can read "
                  f"{v.rrd.name}", file=sys.stderr)
        if p.open_viewer:
            print(f"viewer: {shlex.join(v.command)}" + (f"\nopen {v.url}" if v.url else ""), flush=True)

    v = review(p.path, web=p.web, open_viewer=p.open_viewer, bind=p.bind, web_port=p.web_port, grpc_port=p.port,
               announce=announce)
    if p.open_viewer:
        return ""  # announced before the viewer started
    return f"viewer: {shlex.join(v.command)}" + (f"\nopen {v.url}" if v.url else "")


def _faults(p: Parsed) -> list:
    return [parse_fault(f) for f in p.fault]


def _hil_twin(p: Parsed) -> dict:
    with TwinNode(p[TwinConfig], p[TwinNodeConfig], p[LinkConfig], _faults(p)) as node:
        return node.run()


def _hil_car(p: Parsed) -> dict:
    with CarNode(p[CarNodeConfig], p[LinkConfig], _faults(p)) as node:
        return node.run()


_JSON = Arg(("--json",), {"action": "store_true",
                          "help": "print the result as one JSON object (the only output of commands without a text form)"})
_FAULT = Arg(("--fault",), {"action": "append", "default": [], "help": "inject faults on a key, e.g. "
                            "cmd:drop=0.2,delay=0.05 or camera/image:corrupt=0.1 (repeatable)"})
_TWIN = (TwinConfig, ActuatorProfile, T265Profile, TwinNodeConfig)

def _perception_error(p) -> dict:
    from snowlane.transfer.perception_error import fit_error_model

    if not (p.minutes >= 0 and math.isfinite(p.minutes)):
        raise ValueError(f"--minutes must be a non-negative number, got {p.minutes}")
    say = None if p.json else (lambda msg: print(msg, file=sys.stderr, flush=True))
    model, report = fit_error_model(p.paths, p.centerline_weights, p.camera_calibration, p.minutes, progress=say,
                                    labels=p.labels)
    out = Path(p.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(out)
    report = {"out": str(out), **report}
    out.with_name(out.stem + ".report.json").write_text(json.dumps(report, indent=1))
    return report


def _format_perception_error(r: dict) -> str:
    f = lambda d: " / ".join(f"{v * 100:.1f}" for v in d.values())  # noqa: E731
    return (f"perception error model from {r['frames_labelled']} frames labelled by {r.get('label_source', '?')} "
            f"-> {r['out']}\n"
            f"  error RMS at {' / '.join(r['error_rms_m'])} m ahead: {f(r['error_rms_m'])} cm; bias {f(r['mean_m'])} cm; "
            f"noise {f(r['noise_rms_m'])} cm, frame-to-frame correlation {r['rho']:.2f}; gain "
            f"{' / '.join(f'{g:+.2f}' for g in r['gain_diagonal'])}")


COMMANDS: dict[str, Command] = {
    "drive": Command("drive a classical controller through a snowy town; writes a picture and prints the lateral RMSE",
                     lambda p: drive(p[DriveConfig]), (DriveConfig,), _show_drive),
    "eval": Command("the paper's 50-route protocol (Table II) for one policy", _eval, (EvalConfig,), format_table,
                    args=(Arg(("--per-route",), {"action": "store_true", "help": "keep per-route rows in the JSON"}),),
                    positional=("policy",)),
    "table": Command("Table II for every controller, with figures, into one folder", lambda p: make_table(p[TableConfig]),
                     (TableConfig,), lambda r: "\n".join([r["markdown"], *r["figures"]])),
    "sweep": Command("robustness sweeps (friction, snow, test-time adversary, dead time)",
                     lambda p: run_sweeps(p[SweepConfig]), (SweepConfig,), lambda r: "\n".join(r["figures"])),
    "train": Command("train DDPG, AR-DDPG, AR-RDPG or AR-CADPG", lambda p: train(p[TrainConfig]), (TrainConfig,),
                     positional=("algo",), choices={"algo": ALGORITHMS}),
    "curves": Command("overlay the training curves of several runs", _curves, show=str,
                      args=(Arg(("runs",), {"nargs": "+", "help": "run folders written by 'snowlane train'"}),
                            Arg(("--out",), {"default": "runs/training.png", "help": "output PNG"}))),
    "towns": Command("draw the named towns and their lane graphs to a PNG", lambda p: draw_towns(p.out), show=str,
                     args=(Arg(("--out",), {"default": "runs/towns.png", "help": "output PNG"}),)),
    "perception dataset": Command("the pre-training set: snowy and sunny frames, clean twins, c0..c3",
                                  lambda p: generate(p[DatasetConfig]), (DatasetConfig,)),
    "perception train desnow": Command("the multi-scale dense desnowing network",
                                       lambda p: train_desnow(p[DesnowTrainConfig]), (DesnowTrainConfig,)),
    "perception train centerline": Command("the centreline-coefficient DCNN",
                                           lambda p: train_centerline(p[CenterlineTrainConfig]),
                                           (CenterlineTrainConfig,)),
    "perception eval": Command(
        "desnowing PSNR/SSIM and centreline DCNN errors on the test split",
        lambda p: evaluate_perception(p.dataset, p.weights, p.centerline_weights, p.figure), show=format_perception,
        args=(Arg(("--dataset",), {"default": "runs/perception/dataset", "help": "dataset folder"}),
              Arg(("--weights",), {"default": "", "help": "desnowing weights (default: the shipped ones)"}),
              Arg(("--centerline-weights",), {"default": "", "help": "centreline weights (default: the shipped ones)"}),
              Arg(("--figure",), {"default": "", "help": "also write sample predictions on test images to this PNG"}))),
    "logs info": Command("duration, steps, episodes, drops and contents of a recording", lambda p: info(p.path),
                         show=format_info, args=(Arg(("path",), {"help": "a session .mcap or its folder"}),)),
    "review": Command("open a recording (.rrd, or an .mcap converted on the fly) in rerun", _review, show=str,
                      args=(Arg(("path",), {"help": ".rrd, .mcap or a recording folder"}),
                            Arg(("--web",), {"action": "store_true", "help": "serve the web viewer, not the native one"}),
                            Arg(("--no-open",), {"dest": "open_viewer", "action": "store_false",
                                                 "help": "only convert and print the viewer command (and URL)"}),
                            Arg(("--bind",), {"default": "127.0.0.1", "metavar": "ADDRESS",
                                              "help": "the web viewer's listening address (default: this machine "
                                                      "only; 0.0.0.0 shares the recording with the network)"}),
                            Arg(("--web-port",), {"type": int, "default": 9090, "help": "the web viewer's HTTP port"}),
                            Arg(("--port",), {"type": int, "default": 9876,
                                              "help": "the port the recording is streamed from (gRPC)"}))),
    "demo": Command("a recorded HIL session of the shipped AR-CADPG on a snowy town; prints the summary and how to "
                    "review it", lambda p: run_demo(p[DemoConfig], quiet=p.json), (DemoConfig,), format_summary),
    "hil session": Command(
        "run the twin and the car stack as two processes; print a summary",
        lambda p: run_session(p[TwinConfig], p[TwinNodeConfig], p[CarNodeConfig], p[SessionConfig], _faults(p),
                              quiet=p.json),
        (*_TWIN, CarNodeConfig, SessionConfig), format_summary, (_FAULT,),
        set_by_command=("summary", "started_file", "lockstep")),
    "hil twin": Command("run the twin side only (for two machines)", _hil_twin, (*_TWIN, LinkConfig),
                        lambda r: json.dumps(r, indent=1), (_FAULT,)),
    "hil car": Command("run the car stack only (for two machines, e.g. on the Jetson)", _hil_car,
                       (CarNodeConfig, LinkConfig), json.dumps, (_FAULT,)),
    "hil secure": Command(
        "certificates (a private CA, one per node) and Zenoh configs for a twin and a car on two hosts: mutual TLS "
        "and access control (only the car commands, only the twin sends frames, T265 and map)",
        lambda p: write_secure_setup(p.out, p.host, p.port, p.car_id, tuple(p.extra_host)),
        show=lambda r: "\n".join([f"twin: snowlane hil twin --zenoh-config {r['configs']['twin']} ...",
                                  f"car:  snowlane hil car --zenoh-config {r['configs']['car']} ...   "
                                  f"(copy car.json5, car.pem, car.key and ca.pem to the car)",
                                  f"link: {r['endpoint']}"]),
        args=(Arg(("--out",), {"required": True, "help": "folder for ca.pem, twin/car .pem/.key, twin.json5, car.json5"}),
              Arg(("--host",), {"default": "127.0.0.1", "help": "address the twin listens on (in its certificate)"}),
              Arg(("--extra-host",), {"action": "append", "default": [], "help": "another name or address of the "
                                      "twin's host for its certificate (repeatable)"}),
              Arg(("--port",), {"type": int, "default": 7447, "help": "TCP port of the TLS link"}),
              Arg(("--car-id",), {"default": "jetracer", "help": "the car id the rules are written for"}))),
    "export": Command("ONNX files of the car's nets (a learned policy, or 'perception'), checked against torch, with "
                      "their FLOPs and what they leave of a Jetson Nano's frame (for TensorRT: trtexec)",
                      lambda p: export_onnx(p[ExportConfig]), (ExportConfig,), format_export, positional=("target",)),
    "record": Command("record drives against a reality for transfer (recorded HIL sessions, optionally excited)",
                      lambda p: record(p[RecordConfig]), (RecordConfig,), format_record,
                      choices={"transport": TRANSPORTS}),
    "data info": Command("minutes, transitions, gaps of recordings, and what was skipped and why",
                         lambda p: data_info(p.paths), show=format_data_info,
                         args=(Arg(("paths",), {"nargs": "+", "help": "session .mcap files or folders of them"}),)),
    "data export": Command("write recordings as a Minari dataset (for d3rlpy, CORL, torchrl)",
                           lambda p: export_minari(p.paths, p.minari, p.root or None, p.images, p.image_size),
                           show=lambda r: f"Minari dataset {r['name']}: {r['episodes']} episodes, {r['steps']} steps, "
                                          f"{r['minutes']:.2f} min -> {r['path']}",
                           args=(Arg(("paths",), {"nargs": "+", "help": "session .mcap files or folders of them"}),
                                 Arg(("--minari",), {"required": True, "help": "dataset id, e.g. snowlane/tatami-v0"}),
                                 Arg(("--root",), {"default": "", "help": "datasets folder (default: Minari's, "
                                                   "$MINARI_DATASETS_PATH or ~/.minari/datasets)"}),
                                 Arg(("--images",), {"action": "store_true", "help": "include the camera frames"}),
                                 Arg(("--image-size",), {"type": int, "default": 64, "help": "frame side with --images"}))),
    "identify": Command("system identification from recordings: a calibrated reality profile with intervals, and the "
                        "fidelity check (stock vs calibrated twin on held-out drives)",
                        lambda p: run_identify(p.paths, p[IdentifyConfig],
                                               None if p.json else (lambda msg: print(msg, file=sys.stderr, flush=True))),
                        (IdentifyConfig,), format_identify,
                        args=(Arg(("paths",), {"nargs": "+", "help": "session .mcap files or folders of them"}),)),
    "fine-tune perception": Command(
        "adapt the centreline DCNN to recorded frames, self-labelled (classical labeller + T265 ego-motion)",
        lambda p: fine_tune_perception(p.paths, p[PerceptionTuneConfig],
                                       None if p.json else (lambda msg: print(msg, file=sys.stderr, flush=True))),
        (PerceptionTuneConfig,), format_tune,
        args=(Arg(("paths",), {"nargs": "+", "help": "session .mcap files or folders of them"}),)),
    "perception error": Command(
        "the car's perception error (bias, gain, coloured noise) from its recorded frames, self-labelled: the model "
        "that 'eval/fine-tune --inputs modelled' play in the twin",
        lambda p: _perception_error(p), show=_format_perception_error,
        args=(Arg(("paths",), {"nargs": "+", "help": "session .mcap files or folders of them (best: drives the DCNN "
                                                       "was not fine-tuned on)"}),
              Arg(("--out",), {"required": True, "help": "the model (JSON); a report goes beside it"}),
              Arg(("--centerline-weights",), {"default": "", "help": "the car's centreline weights (default: shipped)"}),
              Arg(("--camera-calibration",), {"default": "", "help": "the car camera's calibration"}),
              Arg(("--minutes",), {"type": float, "default": 0.0, "help": "at most this many minutes of each "
                                                                          "recording (0: all)"}),
              Arg(("--labels",), {"choices": ("hindsight", "labeller"), "default": "hindsight",
                                  "help": "what the perception is compared with: 'hindsight' (the road near the car "
                                          "a moment later, carried back by the T265; covers curves) or 'labeller' "
                                          "(the classical labeller's own labels: straight stretches)"}))),
    "camera capture": Command("take the camera-calibration photos (hand-held board, floor board) through an emulated "
                              "reality's camera", lambda p: capture(p[CaptureConfig]), (CaptureConfig,),
                              lambda r: f"{r['views']} board views + floor.png + board.json -> {r['out']}"),
    "camera calibrate": Command("lens and mount from checkerboard photos (OpenCV): a calibration that rectifies frames "
                                "to the twin's camera", lambda p: calibrate_folder(p.folder, p.out), show=format_calibration,
                                args=(Arg(("folder",), {"help": "view-*.png, floor.png and board.json"}),
                                      Arg(("--out",), {"default": "", "help": "calibration JSON (default FOLDER/camera.json)"}))),
    "fine-tune policy": Command(
        "fine-tune a sim-trained policy on recorded drives (also: snowlane fine-tune POLICY --data DIR ...)",
        lambda p: fine_tune(p.data, p[FineTuneConfig],
                            None if p.json else (lambda msg: print(msg, file=sys.stderr, flush=True))),
        (FineTuneConfig,), format_fine_tune, positional=("policy",),
        args=(Arg(("--data",), {"nargs": "+", "required": True, "help": "session .mcap files or folders of them"}),)),
    "transfer experiment": Command(
        "how much of the sim-to-real gap each fine-tuning method closes per minute of data (G, with intervals)",
        lambda p: run_experiment(p[ExperimentConfig],
                                 None if p.json else (lambda msg: print(msg, file=sys.stderr, flush=True))),
        (ExperimentConfig,), format_experiment),
    "transfer table": Command(
        "the table and figure of every cell stored in an experiment folder (grids run one after another into it)",
        lambda p: stored_table(p.folder, p.policy), show=format_experiment,
        args=(Arg(("folder",), {"help": "the experiment's --out folder"}),
              Arg(("--policy",), {"default": "", "help": "only these policies' rows (comma-separated)"}))),
    "reality show": Command("print a reality profile (--json: the profile file's schema, to save and edit)",
                            lambda p: load_profile(p.name).to_dict(), show=lambda d: format_profile(profile_from_dict(d)),
                            args=(Arg(("name",), {"help": "twin, jetracer-tatami, random:<seed> or a profile file"}),)),
    "reality frame": Command("render the same pose in the twin and in a reality profile, side by side",
                             lambda p: draw_reality_frame(p[RealityFrameConfig]), (RealityFrameConfig,), str,
                             positional=("profile",)),
    "bench env": Command("env steps/s (state and 84x84 image) and renderer ms", lambda p: bench_env(p[EnvBenchConfig]),
                         (EnvBenchConfig,)),
    "bench hil": Command("camera->command latency over the Zenoh link, without and with the policy",
                         lambda p: bench_hil(p[HilBenchConfig]), (HilBenchConfig,)),
    "bench perception": Command("ms per frame of desnowing + centreline DCNN, one core",
                                lambda p: bench_perception(p[PerceptionBenchConfig]), (PerceptionBenchConfig,)),
    "bench viewer": Command("seconds until rerun's web viewer, in a headless Chromium, shows a recording to its last step",
                            lambda p: bench_viewer(p[ViewerBenchConfig]), (ViewerBenchConfig,), positional=("recording",)),
    "bench train": Command("updates/s and policy forward ms per algorithm, one core",
                           lambda p: bench_train(p[TrainBenchConfig]), (TrainBenchConfig,)),
}
GROUPS = {"perception": "perception data and models", "perception train": "train a perception network",
          "logs": "recorded sessions", "hil": "hardware-in-the-loop: the twin and the car stack over Zenoh",
          "bench": "benchmarks that print JSON", "reality": "reality profiles: the car and track the twin plays",
          "data": "recorded drives as data (for transfer and offline RL)",
          "fine-tune": "adapt what was trained in the twin to recorded drives",
          "transfer": "the transfer experiment: recorded minutes -> fine-tuned policies -> gap closed",
          "camera": "calibrate the car's camera (lens and mount) so perception sees the twin's view"}


class _Parser(argparse.ArgumentParser):
    """Argument errors in one line, with where to look (argparse's default prints the whole usage first)."""

    def error(self, message: str):
        print(f"{self.prog}: error: {_one_line(message)} (see '{self.prog} --help')", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="snowlane", description=__doc__.splitlines()[0])
    subparsers = {(): parser.add_subparsers(dest="command", required=True, parser_class=_Parser)}
    for name, cmd in COMMANDS.items():
        words = tuple(name.split())
        for k in range(1, len(words)):  # the groups on the way ('hil', 'perception train')
            group = words[:k]
            if group not in subparsers:
                gp = subparsers[group[:-1]].add_parser(group[-1], help=GROUPS[" ".join(group)])
                subparsers[group] = gp.add_subparsers(dest=f"command_{k}", required=True, parser_class=_Parser,
                                                      metavar="COMMAND")
        p = subparsers[words[:-1]].add_parser(words[-1], help=cmd.help, description=cmd.help)
        p.set_defaults(_command=name)
        _add_config_flags(p, cmd)
        for a in cmd.args:
            p.add_argument(*a.flags, **a.options)
        p.add_argument(*_JSON.flags, **_JSON.options)
    return parser


def strict_json(value):
    """``value`` with every NaN or infinity replaced by None: ``--json`` prints strict JSON (RFC 8259 has no NaN),
    which ``jq`` and JavaScript read; an undefined figure (a gap closed with no gap) reads as null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    return value


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if len(argv) > 1 and argv[0] == "fine-tune" and not argv[1].startswith("-") and argv[1] not in ("perception", "policy"):
        argv.insert(1, "policy")  # 'snowlane fine-tune POLICY --data DIR': the command the project is named for
    args = build_parser().parse_args(argv)
    cmd = COMMANDS[args._command]
    _sigterm_interrupts()
    say = lambda msg: print(f"snowlane {args._command}: error: {_one_line(msg)}", file=sys.stderr)  # noqa: E731
    try:
        result = cmd.run(Parsed(args, cmd.configs))
        as_json = cmd.show is None or getattr(args, "json", False)
        text = json.dumps(strict_json(result), allow_nan=False) if as_json else cmd.show(result)
        if text:  # (a command that already said everything returns "")
            print(text)
    except ValueError as e:  # bad input: a config, an argument, a file
        say(e)
        return 2
    except OSError as e:  # a path the command could not read or write
        say(f"{e.filename or ''}: {e.strerror or e}" if e.filename else e)
        return 2
    except (RuntimeError, TimeoutError) as e:  # a peer that never came, a session that failed
        say(e)
        return 1
    except KeyboardInterrupt:
        print(f"snowlane {args._command}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001  a bug of ours: still one line (SNOWLANE_TRACEBACK=1 shows it whole)
        if os.environ.get("SNOWLANE_TRACEBACK"):
            raise
        say(f"internal error {type(e).__name__}: {e} (please report it; SNOWLANE_TRACEBACK=1 shows where)")
        return 1
    return 0


def _one_line(msg) -> str:
    return " ".join(str(msg).split()) or "failed"


def _sigterm_interrupts() -> None:
    """SIGTERM ends a command as Ctrl-C does, so sessions and recordings close what they hold."""
    def interrupt(signum, frame):
        raise KeyboardInterrupt

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, interrupt)


if __name__ == "__main__":
    sys.exit(main())
