"""Training: the loss goes down, a resumed run equals an uninterrupted one, DDP keeps the
ranks identical (and equals one process with the whole batch), checkpoint errors are clear."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import vfmpc
from vfmpc.data import PushDataset
from vfmpc.model import CDNA, CDNAConfig, CheckpointError, load_model, load_predictor
from vfmpc.model.checkpoint import atomic_torch_save, read_checkpoint
from vfmpc.model.metrics import score_rollout
from vfmpc.model.train import (
    TrainSettings,
    checkpoint_due,
    global_batch_indices,
    moved_pixels,
    save_checkpoint,
    setup_run,
    to_batch,
    train,
    train_step,
    validate,
    validation_due,
    weighted_image_loss,
)

from model_synthetic import write_shards

SIZE, SEQ = 16, 6
CONFIG = CDNAConfig(image_size=SIZE, width=0.25)


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    return write_shards(tmp_path_factory.mktemp("shards"), episodes=40, steps=7, size=SIZE, seed=0, per_shard=10)


@pytest.fixture(scope="module")
def train_set(shards):
    return PushDataset(shards, SEQ, split="train", val_fraction=0.25, in_memory=True)


@pytest.fixture(scope="module")
def val_set(shards):
    return PushDataset(shards, SEQ, split="val", val_fraction=0.25, stride=SEQ)


def settings(**kw) -> TrainSettings:
    base = dict(steps=8, batch=4, seq_len=SEQ, ss_k=20.0, checkpoint_every=4, val_every=4, val_sequences=8)
    return TrainSettings(**{**base, **kw})


def weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, weights_only=True)["model"]


def val_mse(model: CDNA, val_set) -> float:
    batch = torch.utils.data.default_collate([val_set[i] for i in range(len(val_set))])
    return float(score_rollout(model, batch["images"], batch["states"], batch["actions"]).model_mse.mean())


def test_training_lowers_the_validation_loss(tmp_path, train_set, val_set):
    torch.manual_seed(0)
    before = val_mse(CDNA(CONFIG), val_set)  # train() initialises with the same seed
    result = train(tmp_path, CONFIG, settings(steps=30, batch=8, val_every=30, checkpoint_every=30, val_sequences=1000), train_set, val_set,
                   progress=False)
    model, _ = load_model(tmp_path / "model.pt")
    after = val_mse(model, val_set)
    assert result.finished and result.step == 30
    assert after < 0.8 * before, (before, after)
    assert result.val["val_mse"] == pytest.approx(after, rel=1e-4)
    rows = (tmp_path / "log.csv").read_text().strip().splitlines()
    assert len(rows) == 31 and rows[0].startswith("step,")


class CrashAfter(torch.utils.data.Dataset):
    """Raises once `limit` items have been read: a stand-in for a killed run."""

    def __init__(self, base, limit: int) -> None:
        self.base, self.limit, self.reads = base, limit, 0

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, i):
        self.reads += 1
        if self.reads > self.limit:
            raise RuntimeError("simulated kill")
        return self.base[i]


def test_resume_after_a_crash_equals_an_uninterrupted_run(tmp_path, train_set, val_set):
    full, broken = tmp_path / "full", tmp_path / "broken"
    train(full, CONFIG, settings(steps=10), train_set, val_set, progress=False)
    crashing = CrashAfter(train_set, limit=6 * 4)  # dies while loading step 7; last checkpoint: step 4
    with pytest.raises(RuntimeError, match="simulated kill"):
        train(broken, CONFIG, settings(steps=10), crashing, val_set, progress=False)
    assert read_checkpoint(broken / "checkpoint.pt")["step"] == 4
    result = train(broken, CONFIG, settings(steps=10), train_set, val_set, resume=True, progress=False)
    assert result.step == 10
    a, b = weights(full / "model.pt"), weights(broken / "model.pt")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    full_opt = torch.load(full / "checkpoint.pt", weights_only=True)["optimizer"]["state"]
    resumed_opt = torch.load(broken / "checkpoint.pt", weights_only=True)["optimizer"]["state"]
    for k in full_opt:
        assert torch.equal(full_opt[k]["exp_avg_sq"], resumed_opt[k]["exp_avg_sq"])
    # The log reads as one run: steps 1..10 once each, with the same losses.
    log_a = (full / "log.csv").read_text().splitlines()
    log_b = (broken / "log.csv").read_text().splitlines()
    strip = lambda rows: [",".join(r.split(",")[:7]) for r in rows]  # drop elapsed time
    assert strip(log_a) == strip(log_b)


def test_the_pieces_of_train_compose_into_it(tmp_path, train_set, val_set):
    """setup_run, train_step and save_checkpoint called by hand on the batches train() draws
    give train()'s weights; a run set up with resume continues from the saved step."""
    s = settings(steps=3)
    whole, pieces = tmp_path / "whole", tmp_path / "pieces"
    train(whole, CONFIG, s, train_set, val_set, progress=False)
    run = setup_run(pieces, CONFIG, s)
    assert run.step == run.start_step == 0 and run.net is run.model
    run.model.train()
    for step in range(s.steps):
        assert not checkpoint_due(run, stop=False) or step == 0
        batch = torch.utils.data.default_collate([train_set[i] for i in global_batch_indices(step, len(train_set), s.batch, s.seed)])
        losses = train_step(run, *to_batch(batch, run.device))
        assert losses.loss == pytest.approx(losses.image_loss + s.state_loss_weight * losses.state_loss)
    assert run.step == s.steps and validation_due(run) and checkpoint_due(run, stop=False)
    save_checkpoint(run, elapsed=0.0)
    a, b = weights(whole / "model.pt"), weights(pieces / "model.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    resumed = setup_run(pieces, CONFIG, s, resume=True)
    assert resumed.step == resumed.start_step == s.steps
    assert all(torch.equal(v, b[k]) for k, v in resumed.model.state_dict().items())
    assert set(validate(resumed.model, val_set, s, resumed.device)) == {"val_mse", "val_psnr_h3", "val_copy_psnr_h3", "val_ssim_h3"}
    with pytest.raises(ValueError, match="seq_len"):
        train_step(resumed, *(t[:, :-1] if t.ndim > 2 else t for t in to_batch(batch, resumed.device)))


def test_resume_extends_a_finished_run(tmp_path, train_set, val_set):
    full, staged = tmp_path / "full", tmp_path / "staged"
    train(full, CONFIG, settings(steps=8), train_set, val_set, progress=False)
    train(staged, CONFIG, settings(steps=5), train_set, val_set, progress=False)
    train(staged, CONFIG, settings(steps=8), train_set, val_set, resume=True, progress=False)
    a, b = weights(full / "model.pt"), weights(staged / "model.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_fine_tuning_starts_from_the_given_weights(tmp_path, train_set, val_set):
    """init_from loads the weights into a new run (step 0, fresh optimiser), which then trains
    on at its own learning rate; mismatched model flags are refused."""
    base = tmp_path / "base"
    train(base, CONFIG, settings(steps=8), train_set, val_set, progress=False)
    start = weights(base / "model.pt")
    tuned = tmp_path / "tuned"
    # Another seed than the base run: without init_from this run would start elsewhere.
    train(tuned, CONFIG, settings(steps=3, lr=1e-4, seed=1, init_from=str(base / "model.pt")), train_set, val_set,
          progress=False)
    payload = read_checkpoint(tuned / "checkpoint.pt")
    assert payload["step"] == 3 and payload["train"]["init_from"] == str(base / "model.pt")
    after = weights(tuned / "model.pt")
    moved = max(float((after[k] - start[k]).abs().max()) for k in start)
    # The same run without init_from starts from seed 1's random init and stays far away.
    fresh = tmp_path / "fresh"
    train(fresh, CONFIG, settings(steps=3, lr=1e-4, seed=1), train_set, val_set, progress=False)
    far = max(float((weights(fresh / "model.pt")[k] - start[k]).abs().max()) for k in start)
    assert 0.0 < moved < 0.05 * far, (moved, far)
    with pytest.raises(CheckpointError, match="init_from"):
        train(tmp_path / "bad", CDNAConfig(image_size=SIZE, width=0.5), settings(steps=2, init_from=str(base / "model.pt")),
              train_set, val_set, progress=False)
    with pytest.raises(FileNotFoundError):
        train(tmp_path / "missing", CONFIG, settings(steps=2, init_from=str(tmp_path / "nope.pt")), train_set, val_set,
              progress=False)


def test_data_order_is_a_seeded_permutation_per_epoch():
    seen = [i for step in range(5) for i in global_batch_indices(step, 20, 4, seed=3)]
    assert sorted(seen) == list(range(20))
    assert global_batch_indices(7, 20, 4, seed=3) == global_batch_indices(7, 20, 4, seed=3)
    assert global_batch_indices(0, 20, 4, seed=3) != global_batch_indices(0, 20, 4, seed=4)


def test_resume_refuses_mismatches(tmp_path, train_set, val_set):
    train(tmp_path, CONFIG, settings(steps=2, checkpoint_every=2), train_set, val_set, progress=False)
    with pytest.raises(CheckpointError, match="model config"):
        train(tmp_path, CDNAConfig(image_size=SIZE, width=0.5), settings(steps=4), train_set, val_set, resume=True,
              progress=False)
    with pytest.raises(CheckpointError, match="batch"):
        train(tmp_path, CONFIG, settings(steps=4, batch=2), train_set, val_set, resume=True, progress=False)
    with pytest.raises(FileNotFoundError, match="checkpoint"):
        train(tmp_path / "empty", CONFIG, settings(steps=4), train_set, val_set, resume=True, progress=False)
    with pytest.raises(CheckpointError, match="motion_weight"):
        train(tmp_path, CONFIG, settings(steps=4, motion_weight=5.0), train_set, val_set, resume=True, progress=False)
    # A checkpoint written before motion_weight existed was trained with plain L2 (weight 0).
    payload = read_checkpoint(tmp_path / "checkpoint.pt")
    del payload["train"]["motion_weight"]
    payload["config"] = payload["config"].to_json()  # as written to disk
    old = tmp_path / "old"
    old.mkdir()
    atomic_torch_save(payload, old / "checkpoint.pt")
    assert train(old, CONFIG, settings(steps=3), train_set, val_set, resume=True, progress=False).step == 3
    weights_only = tmp_path / "w"
    weights_only.mkdir()
    (weights_only / "checkpoint.pt").write_bytes((tmp_path / "model.pt").read_bytes())
    with pytest.raises(CheckpointError, match="weights-only"):
        train(weights_only, CONFIG, settings(steps=4), train_set, val_set, resume=True, progress=False)


class NotAllowed:
    """An arbitrary class: weights_only loading must refuse to unpickle it."""


def test_bad_checkpoints_raise_clear_errors(tmp_path, train_set, val_set):
    train(tmp_path, CONFIG, settings(steps=1, checkpoint_every=1, val_every=1), train_set, val_set, progress=False)
    good = (tmp_path / "model.pt").read_bytes()
    cases = {
        "garbage.pt": b"this is not a checkpoint",
        "truncated.pt": good[: len(good) // 2],
    }
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(CheckpointError, match="not a readable checkpoint"):
            load_predictor(tmp_path / name)
    atomic_torch_save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="format"):
        load_predictor(tmp_path / "foreign.pt")
    payload = torch.load(tmp_path / "model.pt", weights_only=True)
    atomic_torch_save({**payload, "version": 99}, tmp_path / "future.pt")
    with pytest.raises(CheckpointError, match="version"):
        load_predictor(tmp_path / "future.pt")
    atomic_torch_save({**payload, "config": CDNAConfig(image_size=SIZE, width=0.5).to_json()}, tmp_path / "mismatch.pt")
    with pytest.raises(CheckpointError, match="do not match"):
        load_predictor(tmp_path / "mismatch.pt")
    atomic_torch_save({**payload, "config": '{"image_size": 12}'}, tmp_path / "badconfig.pt")
    with pytest.raises(CheckpointError, match="config"):
        load_predictor(tmp_path / "badconfig.pt")
    torch.save({**payload, "extra": NotAllowed()}, tmp_path / "unsafe.pt")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_predictor(tmp_path / "unsafe.pt")
    with pytest.raises(FileNotFoundError):
        load_predictor(tmp_path / "missing.pt")
    assert load_predictor(tmp_path / "model.pt").config == CONFIG


@pytest.mark.parametrize("motion_weight", ["0", "5"])
def test_ddp_two_processes_keep_identical_weights_equal_to_one_process(tmp_path, shards, motion_weight):
    """torchrun with 2 gloo processes × batch 2 against one process × batch 4: the same global
    batches and (without scheduled-sampling randomness) the same averaged gradients, also with
    the motion-weighted loss (whose normaliser is summed over the ranks)."""
    common = ["--data", str(shards), "--steps", "3", "--seq-len", str(SEQ), "--width", "0.25", "--ss-k", "inf",
              "--val-fraction", "0.25", "--val-every", "3", "--val-sequences", "4", "--checkpoint-every", "3",
              "--motion-weight", motion_weight, "--no-progress"]
    package_root = str(Path(vfmpc.__file__).resolve().parents[1])
    env = {**os.environ, "VFMPC_THREADS": "1", "PYTHONPATH": package_root + os.pathsep + os.environ.get("PYTHONPATH", "")}
    ddp_out, single_out = tmp_path / "ddp", tmp_path / "single"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "vfmpc.model.train", "--out", str(ddp_out), "--batch", "2", *common]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((ddp_out / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["step"] == 3
    digests = summary["rank_parameter_sha256"]
    assert len(digests) == 2 and digests[0] == digests[1]
    proc = subprocess.run([sys.executable, "-m", "vfmpc.model.train", "--out", str(single_out), "--batch", "4", *common],
                          env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    a, b = weights(ddp_out / "model.pt"), weights(single_out / "model.pt")
    torch.manual_seed(0)
    init = CDNA(CONFIG).state_dict()
    assert any(not torch.equal(a[k], init[k]) for k in a)  # it trained
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=2e-5, rtol=1e-4)


def test_moved_pixels_mark_what_changed_since_the_previous_true_frame():
    images = torch.zeros(1, 5, 3, 4, 4)
    images[0, 3, 1, 2, 2] = 0.5      # appears at frame 3 (the second predicted frame) ...
    images[0, 4, 1, 2, 2] = 0.5      # ... and stays: frame 4 has no change there
    images[0, 4, 0, 0, 0] = 0.01     # below the threshold: render noise, not motion
    moved = moved_pixels(images)
    assert moved.shape == (1, 3, 1, 4, 4)
    expected = torch.zeros(1, 3, 1, 4, 4)
    expected[0, 1, 0, 2, 2] = 1.0
    assert torch.equal(moved, expected)


def test_motion_weight_changes_the_fit_and_is_validated(tmp_path, train_set, val_set):
    plain = train(tmp_path / "plain", CONFIG, settings(steps=3), train_set, val_set, progress=False)
    weighted = train(tmp_path / "weighted", CONFIG, settings(steps=3, motion_weight=10.0), train_set, val_set,
                     progress=False)
    assert plain.step == weighted.step == 3
    a, b = weights(tmp_path / "plain" / "model.pt"), weights(tmp_path / "weighted" / "model.pt")
    assert any(not torch.equal(a[k], b[k]) for k in a)
    assert read_checkpoint(tmp_path / "weighted" / "checkpoint.pt")["train"]["motion_weight"] == 10.0
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="motion_weight"):
            settings(motion_weight=bad)


def test_weighted_image_loss_by_hand():
    gen = torch.Generator().manual_seed(0)
    images = torch.rand(2, 5, 3, 4, 4, generator=gen)
    pred = torch.rand(2, 3, 3, 4, 4, generator=gen)
    plain = torch.mean((pred - images[:, 2:]) ** 2)
    assert torch.allclose(weighted_image_loss(pred, images, 0.0), plain)
    # A still sequence except one moved pixel: that pixel's error counts 1 + W times.
    still = torch.zeros(1, 4, 3, 2, 2)
    still[0, 3, :, 0, 0] = 1.0
    guess = torch.zeros(1, 2, 3, 2, 2)
    guess[0, 0] = 0.5  # squared error 0.25 everywhere in predicted frame 0, none in frame 1 ...
    guess[0, 1, :, 0, 0] = 1.0 - 0.2  # ... but the moved pixel, 0.04 per channel
    w = 4.0
    per_pixel = torch.tensor([0.25] * 4 + [0.04, 0, 0, 0])  # frame 0's pixels, then frame 1's
    weights = torch.tensor([1.0] * 4 + [1 + w, 1, 1, 1])
    expected = (per_pixel * weights).sum() * 3 / ((weights.sum()) * 3)
    assert torch.allclose(weighted_image_loss(guess, still, w), expected)


def test_more_masks_start_from_the_trained_models_prediction(tmp_path, train_set, val_set):
    """init_from a model with fewer masks splits its channels (split_masks): the wider model's
    first prediction is the trained one's up to the symmetry-breaking noise, and it trains on."""
    from vfmpc.model.cdna import split_masks

    base = tmp_path / "base"
    train(base, CONFIG, settings(steps=4), train_set, val_set, progress=False)
    trained = load_model(base / "model.pt")[0].eval()
    wide = CDNAConfig(image_size=SIZE, width=0.25, num_masks=8)
    batch = torch.utils.data.default_collate([val_set[i] for i in range(4)])
    args = (batch["images"].float(), batch["states"].float(), batch["actions"].float())
    for noise, tolerance in ((0.0, 1e-5), (1e-3, 1e-2)):
        model = CDNA(wide)
        model.load_state_dict(split_masks(trained.state_dict(), CONFIG, 8, torch.Generator().manual_seed(0), noise))
        model.eval()
        with torch.no_grad():
            a, b = trained.rollout(*args), model.rollout(*args)
        gap = max(float((x.image - y.image).abs().max()) for x, y in zip(a, b))
        assert gap < tolerance, (noise, gap)
        masks = b[0].masks
        assert masks.shape[1] == 9 and torch.allclose(masks.sum(1), torch.ones(()), atol=1e-5)
    train(tmp_path / "wide", wide, settings(steps=2, init_from=str(base / "model.pt")), train_set, val_set,
          progress=False)
    assert load_model(tmp_path / "wide" / "model.pt")[0].config.num_masks == 8
    with pytest.raises(ValueError, match="num_masks"):
        split_masks(trained.state_dict(), CONFIG, 3, torch.Generator())
    with pytest.raises(CheckpointError, match="init_from"):  # fewer masks than the trained model
        train(tmp_path / "narrow", CDNAConfig(image_size=SIZE, width=0.25, num_masks=3),
              settings(steps=2, init_from=str(base / "model.pt")), train_set, val_set, progress=False)


def test_tensorboard_logging_is_asked_for_and_needs_its_package(tmp_path, shards, monkeypatch, capsys):
    import types

    from vfmpc.cli import main

    monkeypatch.setenv("VFMPC_THREADS", "1")
    run = tmp_path / "run"
    argv = ["train", "--data", str(shards), "--out", str(run), "--steps", "2", "--batch", "4", "--seq-len", str(SEQ),
            "--width", "0.25", "--val-every", "2", "--val-sequences", "4", "--quiet", "--tensorboard"]
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # as if the package were not installed
    assert main(argv) == 2
    assert capsys.readouterr().err == ("vfmpc train: error: --tensorboard: the tensorboard package is not "
                                       "installed (pip install 'vfmpc[tensorboard]')\n")
    assert not run.exists()  # refused before anything was loaded or written
    logged: list[tuple] = []

    class Writer:  # stands in for torch's SummaryWriter and records what it is given
        def __init__(self, logdir: str) -> None:
            logged.append(("logdir", logdir))

        def add_scalar(self, key: str, value: float, step: int) -> None:
            assert np.isfinite(value)
            logged.append((key, step))

        def close(self) -> None:
            logged.append(("closed",))

    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", types.SimpleNamespace(SummaryWriter=Writer))
    assert main(argv) == 0
    assert logged[0] == ("logdir", str(run / "tensorboard")) and logged[-1] == ("closed",)
    assert {("loss", 1), ("loss", 2), ("image_loss", 2), ("val_psnr_h3", 2)} <= set(logged)
    logged.clear()
    assert main(argv[:-1] + ["--steps", "3"]) == 0  # without the flag: no writer at all
    assert logged == []


def test_ground_truth_drawn_up_front_equals_drawn_frame_by_frame():
    """GroundTruthChooser.draw makes the same draws as the per-frame calls, so a compiled step
    (which takes the drawn masks) trains on exactly the batches an eager one does."""
    from vfmpc.model.cdna import GroundTruthChooser

    torch.manual_seed(0)
    model = CDNA(CONFIG)
    images, states = torch.rand(6, SEQ, 3, SIZE, SIZE), torch.randn(6, SEQ, 3)
    actions = torch.rand(6, SEQ - 1, 2) * 2 - 1
    chooser = lambda: GroundTruthChooser(6, 30, 20.0, torch.Generator().manual_seed(5), torch.device("cpu"))
    drawn = chooser().draw(SEQ)
    assert drawn.shape == (SEQ - 2, 6) and 0 < int(drawn.sum()) < drawn.numel()
    by_frame = model(images, states, actions, chooser())
    up_front = model(images, states, actions, drawn)
    for a, b in zip(by_frame, up_front):
        assert torch.equal(a.image, b.image) and torch.equal(a.state, b.state)


@pytest.mark.slow
def test_compiled_training_follows_eager_training(tmp_path, shards, monkeypatch):
    """vfmpc train --compile: the same run to float rounding (losses and weights)."""
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "inductor"))
    # Three-frame windows (one predicted step): the smallest graph, the shortest compile.
    short = PushDataset(shards, 3, split="train", val_fraction=0.25, in_memory=True)
    eager = train(tmp_path / "eager", CONFIG, settings(steps=4, seq_len=3, val_every=100), short, None, progress=False)
    compiled = train(tmp_path / "compiled", CONFIG, settings(steps=4, seq_len=3, val_every=100, compile=True), short,
                     None, progress=False)
    assert compiled.step == eager.step == 4
    assert compiled.last_loss == pytest.approx(eager.last_loss, rel=1e-3)
    a, b = weights(tmp_path / "eager" / "model.pt"), weights(tmp_path / "compiled" / "model.pt")
    for k in a:
        torch.testing.assert_close(b[k], a[k], atol=1e-4, rtol=1e-3, msg=k)


def test_batched_windows_equal_the_collated_items(train_set):
    """PushDataset.batch (the training loop's data path) gives exactly default_collate of the
    items, also when the images travel as uint8 and are converted by to_batch."""
    from vfmpc.model.train import to_batch

    items = [3, 0, len(train_set) - 1, 3]
    expected = torch.utils.data.default_collate([train_set[i] for i in items])
    got = train_set.batch(items)
    for key in ("images", "actions", "states"):  # the values and the memory layout (it picks conv algorithms)
        assert got[key].dtype == expected[key].dtype and torch.equal(got[key], expected[key]), key
        assert got[key].stride() == expected[key].stride(), key
    raw = train_set.batch(items, uint8=True)
    assert raw["images"].dtype == torch.uint8
    images, states, actions = to_batch(raw, torch.device("cpu"))
    assert torch.equal(images, expected["images"]) and torch.equal(states, expected["states"])
    assert images.stride() == expected["images"].stride()
    with pytest.raises(IndexError):
        train_set.batch([len(train_set)])


def test_kept_snapshots_are_the_weights_of_their_steps(tmp_path, train_set, val_set):
    """--keep-weights-every N keeps every N-th step's weights beside the latest; a resumed run
    keeps adding them, and the snapshot of the last step is that step's model.pt."""
    from vfmpc.model.train import snapshot_path

    # checkpoint_every 3 is no divisor of 2: every kept step is saved all the same
    train(tmp_path, CONFIG, settings(steps=4, checkpoint_every=3, keep_weights_every=2), train_set, val_set,
          progress=False)
    train(tmp_path, CONFIG, settings(steps=6, checkpoint_every=3, keep_weights_every=2), train_set, val_set,
          resume=True, progress=False)
    kept = sorted(p.name for p in (tmp_path / "snapshots").iterdir())
    assert kept == [snapshot_path(tmp_path, s).name for s in (2, 4, 6)]
    last, latest = weights(snapshot_path(tmp_path, 6)), weights(tmp_path / "model.pt")
    assert all(torch.equal(last[k], latest[k]) for k in latest)
    early = weights(snapshot_path(tmp_path, 2))
    assert any(not torch.equal(early[k], latest[k]) for k in latest)
    with pytest.raises(ValueError, match="keep_weights_every"):
        settings(steps=2, keep_weights_every=-1)


def test_the_torchrun_entry_reports_user_errors_in_one_line(tmp_path, capsys):
    from vfmpc.model.train import main

    assert main(["--data", str(tmp_path / "no-such-data"), "--out", str(tmp_path / "run"), "--steps", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("python -m vfmpc.model.train: error:") and "no-such-data" in err and "\n" not in err


def test_resuming_a_finished_run_takes_no_step_and_writes_strict_json(tmp_path, train_set, val_set):
    import json

    train(tmp_path, CONFIG, settings(steps=2, checkpoint_every=2), train_set, val_set, progress=False)
    before = weights(tmp_path / "model.pt")
    again = train(tmp_path, CONFIG, settings(steps=2, checkpoint_every=2), train_set, val_set, resume=True, progress=False)
    summary = json.loads((tmp_path / "summary.json").read_text(), parse_constant=lambda c: pytest.fail(f"summary has {c}"))
    assert again.step == 2 and summary["step"] == 2 and summary["last_loss"] is None
    after = weights(tmp_path / "model.pt")
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_a_resumed_fine_tune_keeps_its_init_in_config_json(tmp_path, train_set, val_set):
    import json

    base, tuned = tmp_path / "base", tmp_path / "tuned"
    train(base, CONFIG, settings(steps=2), train_set, val_set, progress=False)
    init = str(base / "model.pt")
    train(tuned, CONFIG, settings(steps=2, init_from=init), train_set, val_set, progress=False)
    train(tuned, CONFIG, settings(steps=4), train_set, val_set, resume=True, progress=False)
    recorded = json.loads((tuned / "config.json").read_text())["train"]
    assert recorded["init_from"] == init and recorded["steps"] == 4


def test_init_a_dna_run_from_a_cdna_copies_the_trunk_and_starts_the_head_fresh(tmp_path, train_set, val_set):
    """--transform dna --init CDNA: every trunk weight is the CDNA's, the DNA head is the new
    run's own initialisation; a config that differs in more than the transform is refused."""
    from vfmpc.model.cdna import transfer_trunk

    base = tmp_path / "base"
    train(base, CONFIG, settings(steps=2), train_set, val_set, progress=False)
    trained, _ = load_model(base / "model.pt")
    dna = CDNAConfig(image_size=SIZE, width=0.25, transform="dna")
    fresh = CDNA(dna).state_dict()
    state = transfer_trunk(trained.state_dict(), CONFIG, dna, fresh)
    trunk = [k for k in fresh if not k.startswith("flow_head.")]
    assert trunk and all(torch.equal(state[k], trained.state_dict()[k]) for k in trunk)
    assert all(torch.equal(state[k], fresh[k]) for k in ("flow_head.weight", "flow_head.bias"))
    train(tmp_path / "dna", dna, settings(steps=1, init_from=str(base / "model.pt")), train_set, val_set,
          progress=False)
    assert load_model(tmp_path / "dna" / "model.pt")[0].config.transform == "dna"
    with pytest.raises(ValueError, match="only transform and num_masks"):
        transfer_trunk(trained.state_dict(), CONFIG, CDNAConfig(image_size=SIZE, width=0.5, transform="dna"), fresh)
    with pytest.raises(CheckpointError, match="init_from"):
        train(tmp_path / "bad", CDNAConfig(image_size=SIZE, width=0.5, transform="dna"),
              settings(steps=1, init_from=str(base / "model.pt")), train_set, val_set, progress=False)
