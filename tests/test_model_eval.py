"""Metrics against independent references, `vfmpc train` / `vfmpc model-eval` end to end on
collected-format shards, and the shipped default checkpoint."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from vfmpc.cli import main as cli_main
from vfmpc.model import load_predictor
from vfmpc.model.checkpoint import DEFAULT_WEIGHTS, read_checkpoint
from vfmpc.model.metrics import psnr, ssim

from model_synthetic import write_shards


def reference_ssim(x: np.ndarray, y: np.ndarray) -> float:
    """Wang et al. 2004 with an 11×11 Gaussian (σ 1.5) at every valid window, by loops."""
    g = np.exp(-((np.arange(11) - 5.0) ** 2) / (2 * 1.5**2))
    w = np.outer(g, g) / np.outer(g, g).sum()
    c1, c2 = 0.01**2, 0.03**2
    vals = []
    for ch in range(x.shape[0]):
        for i in range(x.shape[1] - 10):
            for j in range(x.shape[2] - 10):
                a, b = x[ch, i : i + 11, j : j + 11], y[ch, i : i + 11, j : j + 11]
                ma, mb = (w * a).sum(), (w * b).sum()
                va, vb = (w * (a - ma) ** 2).sum(), (w * (b - mb) ** 2).sum()
                cov = (w * (a - ma) * (b - mb)).sum()
                vals.append(((2 * ma * mb + c1) * (2 * cov + c2)) / ((ma**2 + mb**2 + c1) * (va + vb + c2)))
    return float(np.mean(vals))


def test_psnr_and_ssim_match_references():
    rng = np.random.default_rng(0)
    x = rng.uniform(size=(3, 14, 13))
    y = np.clip(x + rng.normal(scale=0.1, size=x.shape), 0, 1)
    got_psnr = float(psnr(torch.from_numpy(x), torch.from_numpy(y)))
    assert got_psnr == pytest.approx(10 * np.log10(1 / np.mean((x - y) ** 2)), rel=1e-9)
    got = float(ssim(torch.from_numpy(x)[None], torch.from_numpy(y)[None])[0])
    assert got == pytest.approx(reference_ssim(x, y), abs=1e-9)
    assert float(ssim(torch.from_numpy(x)[None], torch.from_numpy(x)[None])[0]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="ssim"):
        ssim(torch.zeros(1, 3, 8, 8), torch.zeros(1, 3, 8, 8))


def test_train_and_model_eval_cli(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("VFMPC_THREADS", "1")
    data = write_shards(tmp_path / "data", episodes=24, steps=10, size=16, seed=3, per_shard=8)
    run = tmp_path / "run"
    assert cli_main(["train", "--data", str(data), "--out", str(run), "--steps", "4", "--batch", "4", "--width", "0.25",
                     "--checkpoint-every", "2", "--val-every", "2", "--val-sequences", "4", "--no-progress"]) == 0
    assert (run / "model.pt").exists() and (run / "checkpoint.pt").exists()
    rows = (run / "log.csv").read_text().splitlines()
    assert len(rows) == 5 and rows[2].split(",")[-4] != ""  # validation logged at step 2
    out_json = tmp_path / "eval.json"
    gifs = tmp_path / "gifs"
    assert cli_main(["model-eval", "--checkpoint", str(run / "model.pt"), "--data", str(data), "--json", str(out_json),
                     "--gif", str(gifs), "--gif-count", "2"]) == 0
    table = capsys.readouterr().out
    assert "PSNR@3" in table and "copy-last" in table
    result = json.loads(out_json.read_text())
    assert result["sequences"] == 24  # one non-overlapping 10-frame window per 11-frame episode
    for key in ("model", "copy_last"):
        assert set(result[key]["psnr"]) == {"3", "8"} and set(result[key]["ssim"]) == {"3", "8"}
        assert len(result[key]["psnr_per_step"]) == 8
        assert result[key]["psnr"]["3"] == pytest.approx(np.mean(result[key]["psnr_per_step"][:3]))
    import imageio.v2 as imageio

    frames = imageio.mimread(gifs / "sequence-000.gif")
    assert len(frames) == 10 and frames[0].shape[1] == 4 * frames[0].shape[0]  # truth | pred | 2 masks
    assert len(list(gifs.glob("*.gif"))) == 2


def test_default_checkpoint_ships_loads_and_predicts():
    assert DEFAULT_WEIGHTS.is_file()
    assert DEFAULT_WEIGHTS.stat().st_size <= 10 * 2**20
    payload = read_checkpoint("default")
    assert set(payload) == {"format", "version", "config", "model"}  # weights only
    pred = load_predictor("default", device="cpu")
    assert (pred.image_size, pred.action_dim, pred.state_dim) == (64, 2, 3)
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    states = np.zeros((2, 3), np.float32)
    actions = rng.uniform(-1, 1, (4, 3, 2)).astype(np.float32)
    out = pred.predict_flows(images, states, actions)
    masks = pred.config.num_masks
    assert masks == 10  # the session-8 checkpoint (RECIPE.md)
    assert out.kernels.shape == (4, 3, masks, 5, 5) and out.masks.shape == (4, 3, masks + 1, 64, 64)
    np.testing.assert_allclose(out.masks.sum(axis=2), 1.0, atol=1e-5)
    assert np.isfinite(out.images).all()
