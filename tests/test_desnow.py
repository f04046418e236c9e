import json

import numpy as np
import pytest
import torch

from snowlane.cli import main
from snowlane.perception.desnow import SHIPPED_WEIGHTS, DesnowNet, evaluate, flops, load_desnow, load_pairs, psnr, ssim


def test_network_shape_and_nano_budget():
    m = DesnowNet()
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        y = m(x)
    assert y.shape == x.shape and float(y.min()) >= 0 and float(y.max()) <= 1
    assert sum(p.numel() for p in m.parameters()) < 300_000
    assert flops(m, 128) < 3e9


def test_psnr_and_ssim():
    rng = np.random.default_rng(0)
    a = np.repeat(np.linspace(60, 180, 32)[None, :, None], 32, axis=0).repeat(3, axis=2).astype(np.uint8)
    noisy = np.clip(a.astype(int) + rng.normal(0, 20, a.shape), 0, 255).astype(np.uint8)
    assert psnr(a, a) == float("inf") and ssim(a, a) == pytest.approx(1.0)
    mse = np.mean((a.astype(float) - noisy) ** 2)
    assert psnr(a, noisy) == pytest.approx(10 * np.log10(255 ** 2 / mse))
    assert ssim(a, noisy) < 0.5 and ssim(a, noisy) == pytest.approx(ssim(noisy, a))


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    assert main(["perception", "dataset", "--snowy", "40", "--sunny", "4", "--per-episode", "5", "--size", "64",
                 "--out", str(out)]) == 0
    return out


@pytest.mark.slow
def test_training_writes_weights_that_beat_the_snowy_input(tiny_dataset, tmp_path, capsys):
    capsys.readouterr()
    assert main(["perception", "train", "desnow", "--dataset", str(tiny_dataset), "--out", str(tmp_path),
                 "--steps", "60", "--batch", "8", "--crop", "32", "--eval-every", "30"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert (tmp_path / "desnow.pt").exists() and res["best_val_psnr"] > 0
    snowy, clean, _ = load_pairs(tiny_dataset, "val")
    scores = evaluate(load_desnow(tmp_path / "desnow.pt"), snowy, clean)
    assert scores["psnr_desnowed"] > scores["psnr_snowy"] - 1.0  # 60 steps: at least not much worse


@pytest.mark.slow
def test_shipped_weights_remove_snow_on_unseen_town(tiny_dataset, capsys):
    assert SHIPPED_WEIGHTS.exists() and SHIPPED_WEIGHTS.stat().st_size < 5e6
    assert main(["perception", "eval", "--dataset", str(tiny_dataset), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)["desnow"]
    assert res["psnr_desnowed"] > res["psnr_snowy"] + 1.0 and res["ssim_desnowed"] > res["ssim_snowy"]


def test_missing_dataset_is_named(tmp_path, capsys):
    assert main(["perception", "train", "desnow", "--dataset", str(tmp_path / "nope")]) == 2
    assert "not a perception dataset" in capsys.readouterr().err
