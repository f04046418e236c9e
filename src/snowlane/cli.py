"""The ``snowlane`` command: thin argument parsing over library functions."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys


def _add_fields(parser: argparse.ArgumentParser, cls, skip: tuple[str, ...] = ()) -> None:
    """One ``--flag`` per dataclass field, typed from its default, help from its docstring."""
    docs = _field_docs(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        flag = "--" + f.name.replace("_", "-")
        default = f.default
        if default is dataclasses.MISSING:  # nested config (default_factory): flattened by the caller if wanted
            continue
        if isinstance(default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, dest=f.name,
                                help=docs.get(f.name, ""))
            continue
        kind = type(default) if default is not None else str
        parser.add_argument(flag, type=kind, default=default, dest=f.name,
                            help=f"{docs.get(f.name, '')} (default: {default})")


def _field_docs(cls) -> dict[str, str]:
    import ast
    import inspect
    import textwrap

    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant):
            docs[a.target.id] = str(b.value.value).strip().replace("%", "%%")
    return docs


def _build(cls, ns: argparse.Namespace):
    return cls(**{f.name: getattr(ns, f.name) for f in dataclasses.fields(cls) if hasattr(ns, f.name)})


def main(argv: list[str] | None = None) -> int:
    from snowlane.agents.bench import TrainBenchConfig
    from snowlane.agents.config import ALGORITHMS
    from snowlane.agents.train import TrainConfig
    from snowlane.eval.drive import DriveConfig
    from snowlane.eval.protocol import EvalConfig
    from snowlane.eval.sweep import SweepConfig
    from snowlane.eval.table import TableConfig
    from snowlane.perception.centerline import CenterlineTrainConfig
    from snowlane.perception.desnow import DesnowTrainConfig
    from snowlane.sim.bench import EnvBenchConfig, PerceptionBenchConfig
    from snowlane.sim.dataset import DatasetConfig

    parser = argparse.ArgumentParser(prog="snowlane", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p_drive = sub.add_parser("drive", help="drive a classical controller through a snowy town; "
                                           "writes a picture and prints the lateral RMSE")
    _add_fields(p_drive, DriveConfig)
    p_drive.add_argument("--json", action="store_true", help="print the summary as JSON")
    p_eval = sub.add_parser("eval", help="the paper's 50-route protocol (Table II) for one policy")
    p_eval.add_argument("policy", help="ddpg, ar-ddpg, ar-rdpg, ar-cadpg, stanley, pure-pursuit or a checkpoint path")
    _add_fields(p_eval, EvalConfig, skip=("policy",))
    p_eval.add_argument("--json", action="store_true", help="print one JSON object")
    p_eval.add_argument("--per-route", action="store_true", help="keep per-route rows in the JSON")
    p_table = sub.add_parser("table", help="Table II for every controller, with figures, into one folder")
    _add_fields(p_table, TableConfig)
    p_sweep = sub.add_parser("sweep", help="robustness sweeps (friction, snow, test-time adversary, dead time)")
    _add_fields(p_sweep, SweepConfig)
    p_perc = sub.add_parser("perception", help="perception data and models")
    psub = p_perc.add_subparsers(dest="perception_command", required=True)
    p_ds = psub.add_parser("dataset", help="the pre-training set: snowy and sunny frames, clean twins, c0..c3")
    _add_fields(p_ds, DatasetConfig)
    p_pt = psub.add_parser("train", help="train a perception network")
    ptsub = p_pt.add_subparsers(dest="network", required=True)
    p_ptd = ptsub.add_parser("desnow", help="the multi-scale dense desnowing network")
    _add_fields(p_ptd, DesnowTrainConfig)
    p_ptc = ptsub.add_parser("centerline", help="the centreline-coefficient DCNN")
    _add_fields(p_ptc, CenterlineTrainConfig)
    p_pe = psub.add_parser("eval", help="desnowing PSNR/SSIM and centreline DCNN errors on the test split")
    p_pe.add_argument("--dataset", default="runs/perception/dataset", help="dataset folder")
    p_pe.add_argument("--weights", default="", help="desnowing weights (default: the shipped ones)")
    p_pe.add_argument("--centerline-weights", default="", help="centreline DCNN weights (default: the shipped ones)")
    p_pe.add_argument("--figure", default="", help="also write sample predictions on test images to this PNG")
    p_pe.add_argument("--json", action="store_true", help="print JSON")
    p_towns = sub.add_parser("towns", help="draw the named towns and their lane graphs to a PNG")
    p_towns.add_argument("--out", default="runs/towns.png", help="output PNG (default: runs/towns.png)")
    p_train = sub.add_parser("train", help="train DDPG, AR-DDPG, AR-RDPG or AR-CADPG")
    p_train.add_argument("algo", choices=ALGORITHMS, help="the algorithm")
    _add_fields(p_train, TrainConfig, skip=("algo", "progress"))
    p_train.add_argument("--no-progress", dest="progress", action="store_false", help="hide the progress bar")
    p_curves = sub.add_parser("curves", help="overlay the training curves of several runs")
    p_curves.add_argument("runs", nargs="+", help="run folders written by 'snowlane train'")
    p_curves.add_argument("--out", default="runs/training.png", help="output PNG (default: runs/training.png)")
    p_logs = sub.add_parser("logs", help="recorded sessions")
    lsub = p_logs.add_subparsers(dest="logs_command", required=True)
    p_info = lsub.add_parser("info", help="duration, steps, episodes, drops and contents of a recording")
    p_info.add_argument("path", help="a session .mcap")
    p_info.add_argument("--json", action="store_true", help="print JSON")
    p_review = sub.add_parser("review", help="open a recording (.rrd, or an .mcap converted on the fly) in rerun")
    p_review.add_argument("path", help=".rrd or .mcap")
    p_review.add_argument("--web", action="store_true", help="serve the web viewer instead of the native one")
    p_review.add_argument("--no-open", dest="open_viewer", action="store_false",
                          help="only convert and print the viewer command")
    from snowlane.hil.car import CarNodeConfig
    from snowlane.hil.link import LinkConfig
    from snowlane.hil.session import DemoConfig, SessionConfig
    from snowlane.hil.twin import TwinConfig, TwinNodeConfig
    from snowlane.real.emulated import ActuatorProfile, T265Profile

    p_demo = sub.add_parser("demo", help="a recorded HIL session of the shipped AR-CADPG on a snowy town; prints "
                                         "the summary and how to review it")
    _add_fields(p_demo, DemoConfig)
    p_demo.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p_hil = sub.add_parser("hil", help="hardware-in-the-loop: the twin and the car stack over Zenoh")
    hsub = p_hil.add_subparsers(dest="hil_command", required=True)
    fault_help = "inject faults on a key, e.g. cmd:drop=0.2,delay=0.05 or camera/image:corrupt=0.1 (repeatable)"
    p_hs = hsub.add_parser("session", help="run the twin and the car stack as two processes; print a summary")
    p_ht = hsub.add_parser("twin", help="run the twin side only (for two machines)")
    p_hc = hsub.add_parser("car", help="run the car stack only (for two machines, e.g. on the Jetson)")
    for p in (p_hs, p_ht):
        _add_fields(p, TwinConfig)
        _add_fields(p, ActuatorProfile)
        _add_fields(p, T265Profile)
        _add_fields(p, TwinNodeConfig, skip=("summary", "car_id") if p is p_hs else ())
    _add_fields(p_hs, CarNodeConfig, skip=("summary", "start_timeout_s", "rt_priority"))  # --rt-priority: both
    _add_fields(p_hc, CarNodeConfig)
    _add_fields(p_hs, SessionConfig)
    for p in (p_ht, p_hc):
        _add_fields(p, LinkConfig)
    for p in (p_hs, p_ht, p_hc):
        p.add_argument("--fault", action="append", default=[], help=fault_help)
        p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p_bench = sub.add_parser("bench", help="benchmarks that print JSON")
    bsub = p_bench.add_subparsers(dest="target", required=True)
    p_benv = bsub.add_parser("env", help="env steps/s (state and 84x84 image) and renderer ms")
    _add_fields(p_benv, EnvBenchConfig)
    p_benv.add_argument("--json", action="store_true", help="print JSON (the default output too)")
    from snowlane.hil.bench import HilBenchConfig

    p_bhil = bsub.add_parser("hil", help="camera->command latency over the Zenoh link, without and with the policy")
    _add_fields(p_bhil, HilBenchConfig)
    p_bhil.add_argument("--json", action="store_true", help="print JSON (the default output too)")
    p_bperc = bsub.add_parser("perception", help="ms per frame of desnowing + centreline DCNN, one core")
    _add_fields(p_bperc, PerceptionBenchConfig)
    p_bperc.add_argument("--json", action="store_true", help="print JSON (the default output too)")
    p_btrain = bsub.add_parser("train", help="updates/s and policy forward ms per algorithm, one core")
    _add_fields(p_btrain, TrainBenchConfig)
    p_btrain.add_argument("--json", action="store_true", help="print JSON (the default output too)")

    args = parser.parse_args(argv)
    try:
        if args.command == "drive":
            from snowlane.eval.drive import drive

            summary = drive(_build(DriveConfig, args))
            if args.json:
                print(json.dumps(summary))
            else:
                print(f"{summary['controller']} in {summary['town']} (snow {summary['snow']}, "
                      f"mu {summary['friction']}, seed {summary['seed']}): {summary['steps']} steps, "
                      f"{summary['distance_m']:.1f} of {summary['route_length_m']:.1f} m, end: {summary['event']}")
                print(f"lateral RMSE {summary['rmse_m']:.4f} m  nRMSE {summary['nrmse']:.4f}  "
                      f"sigma {summary['std_m']:.4f} m  mean speed {summary['mean_speed_mps']:.2f} m/s")
                print(f"picture: {summary['picture']}")
                for r in summary["recordings"]:
                    print(f"recording: {r}   (snowlane review {r})")
        elif args.command == "eval":
            from snowlane.eval.protocol import evaluate_policy, format_table

            res = evaluate_policy(_build(EvalConfig, args))
            if not args.per_route:
                res.pop("per_route")
            print(json.dumps(res) if args.json else format_table(res))
        elif args.command == "table":
            from snowlane.eval.table import make_table

            res = make_table(_build(TableConfig, args))
            print(res["markdown"])
            print("\n".join(res["figures"]))
        elif args.command == "sweep":
            from snowlane.eval.sweep import run_sweeps

            print("\n".join(run_sweeps(_build(SweepConfig, args))["figures"]))
        elif args.command == "logs":
            from snowlane.logs.reader import info

            res = info(args.path)
            if args.json:
                print(json.dumps(res))
            else:
                print(f"{res['path']}: {res['episodes']} episode(s), {res['steps']} steps, {res['duration_s']:.1f} s "
                      f"sim time, {res['bytes'] / 1e6:.1f} MB, drops {res['drops']}"
                      + ("  [TRUNCATED: its writer died; read up to the last complete chunk]" if res["truncated"] else ""))
                for k, v in res["topics"].items():
                    print(f"  {k:<28}{v:>8}")
                print(f"  events: {res['events']}")
                print(f"  ground truth: {res['ground_truth_file'] or 'none'}")
        elif args.command == "review":
            from snowlane.logs.review import review

            rrd, cmd = review(args.path, web=args.web, open_viewer=args.open_viewer)
            print(" ".join(cmd))
        elif args.command == "perception" and args.perception_command == "dataset":
            from snowlane.sim.dataset import generate

            print(json.dumps(generate(_build(DatasetConfig, args))))
        elif args.command == "perception" and args.perception_command == "train" and args.network == "desnow":
            from snowlane.perception.desnow import train_desnow

            print(json.dumps(train_desnow(_build(DesnowTrainConfig, args))))
        elif args.command == "perception" and args.perception_command == "train":
            from snowlane.perception.centerline import train_centerline

            print(json.dumps(train_centerline(_build(CenterlineTrainConfig, args))))
        elif args.command == "perception" and args.perception_command == "eval":
            from snowlane.perception.evaluate import evaluate_perception, format_perception

            res = evaluate_perception(args.dataset, args.weights, args.centerline_weights, args.figure)
            print(json.dumps(res) if args.json else format_perception(res))
        elif args.command == "towns":
            from snowlane.sim.towns_figure import draw_towns

            print(draw_towns(args.out))
        elif args.command == "train":
            from snowlane.agents.train import train

            print(json.dumps(train(_build(TrainConfig, args))))
        elif args.command == "curves":
            from pathlib import Path

            from snowlane.agents.curves import plot_training

            missing = [r for r in args.runs if not (Path(r) / "metrics.csv").exists()]
            if missing:
                raise ValueError(f"not training runs (no metrics.csv): {', '.join(missing)}")
            print(plot_training([Path(r) for r in args.runs], Path(args.out)))
        elif args.command == "demo":
            from snowlane.hil.session import format_summary, run_demo

            res = run_demo(_build(DemoConfig, args), quiet=args.json)
            print(json.dumps(res) if args.json else format_summary(res))
        elif args.command == "hil":
            from snowlane.hil.faults import parse_fault

            faults = [parse_fault(f) for f in args.fault]
            twin = dataclasses.replace(_build(TwinConfig, args), actuators=_build(ActuatorProfile, args),
                                       t265=_build(T265Profile, args)) if args.hil_command != "car" else None
            if args.hil_command == "session":
                from snowlane.hil.session import format_summary, run_session

                res = run_session(twin, _build(TwinNodeConfig, args), _build(CarNodeConfig, args),
                                  _build(SessionConfig, args), faults, quiet=args.json)
                print(json.dumps(res) if args.json else format_summary(res))
            elif args.hil_command == "twin":
                from snowlane.hil.twin import TwinNode

                node = TwinNode(twin, _build(TwinNodeConfig, args), _build(LinkConfig, args), faults)
                try:
                    res = node.run()
                finally:
                    node.close()
                print(json.dumps(res) if args.json else json.dumps(res, indent=1))
            else:
                from snowlane.hil.car import CarNode

                node = CarNode(_build(CarNodeConfig, args), _build(LinkConfig, args), faults)
                try:
                    res = node.run()
                finally:
                    node.close()
                print(json.dumps(res))
        elif args.command == "bench" and args.target == "hil":
            from snowlane.hil.bench import bench_hil

            print(json.dumps(bench_hil(_build(HilBenchConfig, args))))
        elif args.command == "bench" and args.target == "perception":
            from snowlane.sim.bench import bench_perception

            print(json.dumps(bench_perception(_build(PerceptionBenchConfig, args))))
        elif args.command == "bench" and args.target == "train":
            from snowlane.agents.bench import bench_train

            print(json.dumps(bench_train(_build(TrainBenchConfig, args))))
        elif args.command == "bench" and args.target == "env":
            from snowlane.sim.bench import bench_env

            print(json.dumps(bench_env(_build(EnvBenchConfig, args))))
    except ValueError as e:
        print(f"snowlane {args.command}: error: {e}", file=sys.stderr)
        return 2
    except (RuntimeError, TimeoutError) as e:  # a peer that never came, a session that failed
        print(f"snowlane {args.command}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"snowlane {args.command}: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
