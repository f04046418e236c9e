"""Every command that reads a file, given a folder, a missing path, an empty file and random bytes: one line
on stderr that names the problem, exit code 2, never a traceback and never advice to load untrusted pickles."""

import numpy as np
import pytest

from snowlane.cli import main

# (argv with {p} for the bad path, the suffix the command expects of a file)
COMMANDS = [
    ("logs info {p}", ".mcap"),
    ("review {p} --no-open", ".rrd"),
    ("review {p} --no-open", ".mcap"),
    ("data info {p}", ".mcap"),
    ("data export {p} --minari test/bad-v0 --root {tmp}/minari", ".mcap"),
    ("identify {p} --out {tmp}/calibrated.json", ".mcap"),
    ("fine-tune perception {p} --out {tmp}/w.pt", ".mcap"),
    ("fine-tune ddpg --data {p} --out {tmp}/ft", ".mcap"),
    ("fine-tune {p} --data {tmp} --out {tmp}/ft", ".pt"),
    ("camera calibrate {p}", ".png"),
    ("reality show {p}", ".json"),
    ("reality frame {p} --out {tmp}/f.png", ".json"),
    ("eval {p} --routes 1", ".pt"),
    ("eval stanley --routes 1 --reality {p}", ".json"),
    ("eval stanley --routes 1 --inputs perceived --centerline-weights {p}", ".pt"),
    ("eval stanley --routes 1 --inputs perceived --camera-calibration {p}", ".json"),
    ("curves {p} --out {tmp}/c.png", ".csv"),
    ("train ddpg --steps 10 --randomize {p} --out {tmp}/train", ".json"),
    ("train ddpg --steps 10 --resume {p} --out {tmp}/train", ".pt"),
    ("hil car --policy {p}", ".pt"),
    ("hil car --policy stanley --calibration {p}", ".json"),
    ("hil car --policy stanley --camera-calibration {p}", ".json"),
    ("hil car --policy stanley --centerline-weights {p}", ".pt"),
    ("hil twin --zenoh-config {p}", ".json5"),
    ("hil session --policy {p}", ".pt"),
    ("hil session --reality {p}", ".json"),
    ("hil session --calibration {p}", ".json"),
    ("record --reality {p} --minutes 0.1 --out {tmp}/rec", ".json"),
    ("perception eval --dataset {p}", ""),
    ("transfer experiment --reality {p} --out {tmp}/exp", ".json"),
]
KINDS = ("folder", "missing", "empty", "random")


def _bad_path(tmp_path, kind: str, suffix: str):
    if kind == "folder":
        p = tmp_path / f"a_folder{suffix}"
        p.mkdir()
    elif kind == "missing":
        p = tmp_path / f"missing{suffix}"
    elif kind == "empty":
        p = tmp_path / f"empty{suffix}"
        p.write_bytes(b"")
    else:
        p = tmp_path / f"random{suffix}"
        p.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    return p


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("template,suffix", COMMANDS)
def test_a_bad_path_is_one_clear_line_and_exit_2(template, suffix, kind, tmp_path, capsys):
    if kind == "folder" and template.startswith("fine-tune ddpg --data"):
        pytest.skip("an empty folder is the empty-data case, tested in test_finetune")
    p = _bad_path(tmp_path, kind, suffix)
    work = tmp_path / "work"
    work.mkdir()
    argv = template.format(p=p, tmp=work).split()
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    lines = err.splitlines()
    assert rc == 2, (argv, err)
    assert len(lines) == 1 and "Traceback" not in err, err
    assert "weights_only=False" not in err and "error:" in lines[0]


def test_a_checkpoint_that_would_run_code_is_refused_without_unsafe_advice(tmp_path, capsys):
    import pathlib

    import torch

    evil = tmp_path / "evil.pt"
    torch.save({"config": {"algo": "ddpg"}, "nets": {}, "norm": {}, "payload": pathlib.PurePosixPath("/")}, evil)
    assert main(["eval", str(evil), "--routes", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "refused" in err and "weights_only" not in err


def test_weights_of_the_wrong_shape_name_the_tensor(tmp_path, capsys):
    import torch

    from snowlane.agents.registry import shipped_policy_path

    ck = torch.load(shipped_policy_path("ddpg"), weights_only=True)
    net = next(n for n, sd in ck["nets"].items() if sd)
    name = next(iter(ck["nets"][net]))
    ck["nets"][net][name] = torch.zeros(3, 3)
    bad = tmp_path / "bad.pt"
    torch.save(ck, bad)
    assert main(["eval", str(bad), "--routes", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "do not fit" in err and "size mismatch" in err and name in err
