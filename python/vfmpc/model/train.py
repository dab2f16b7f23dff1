"""``vfmpc train``: fit the CDNA model to collected push episodes.

Adam, an L2 image loss over the predicted frames plus a small L2 state loss, two context
frames, scheduled sampling with Finn et al.'s inverse-sigmoid schedule.

Exact resumption: every random choice is a function of (seed, step, rank) — the data order is
a seeded permutation per epoch, the scheduled-sampling draws use a generator seeded per step —
so a training checkpoint (weights, Adam state, step, RNG states) is all that a resumed run
needs to continue exactly as an uninterrupted one; steps done after the last checkpoint are
recomputed identically.

Multi-process: ``torchrun --nproc_per_node=2 -m vfmpc.model.train ...`` trains with
DistributedDataParallel (gloo on CPU, NCCL on GPUs); each rank takes its slice of the global
batch, so the global batch is ``--batch`` × world size.
"""
from __future__ import annotations

import argparse
import csv
import functools
import dataclasses
import hashlib
import json
import math
import os
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, NoReturn, Sequence

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset

from vfmpc.data.dataset import IMAGE_SCALE
from vfmpc.errors import InputError, InputNotFoundError, user_input
from vfmpc.files import atomic_write, write_json_atomic
from vfmpc.model.cdna import (CDNA, CDNAConfig, CONTEXT_FRAMES, GroundTruthChooser, count_parameters,
                              ground_truth_count, split_masks, transfer_trunk)
from vfmpc.model.backends import CPU_KERNEL_CONFIGS
from vfmpc.model.checkpoint import (
    FORMAT,
    VERSION,
    CheckpointError,
    atomic_torch_save,
    load_model_state,
    prepare_run_dir,
    read_checkpoint,
    resolve_checkpoint,
    save_run_state,
    weights_payload,
)
from vfmpc.model.metrics import score_rollout
from vfmpc.model.predictor import choose_device, configure_threads

CHECKPOINT_NAME = "checkpoint.pt"  # full training state, latest
SNAPSHOT_DIR = "snapshots"  # weights kept by --keep-weights-every
WEIGHTS_NAME = "model.pt"  # weights-only, what load_predictor reads
LOG_NAME = "log.csv"
SUMMARY_NAME = "summary.json"
LOG_FIELDS = [
    "step", "epoch", "loss", "image_loss", "state_loss", "train_psnr", "ground_truth_fraction",
    "lr", "elapsed_s", "val_mse", "val_psnr_h3", "val_copy_psnr_h3", "val_ssim_h3",
]
# Settings that must agree between a checkpoint and a resumed run for exact continuation.
RESUME_KEYS = ("seed", "batch", "seq_len", "lr", "ss_k", "state_loss_weight", "world_size", "motion_weight")
# Settings added later: a checkpoint without them was trained with these values.
RESUME_DEFAULTS = {"motion_weight": 0.0}


@dataclass(frozen=True)
class TrainSettings:
    steps: int
    batch: int = 16  # per process
    seq_len: int = 10
    lr: float = 1e-3
    seed: int = 0
    ss_k: float = 400.0  # scheduled-sampling k; inf = always feed the ground truth
    state_loss_weight: float = 0.1
    checkpoint_every: int = 200
    val_every: int = 200
    val_sequences: int = 128
    workers: int = 0
    max_minutes: float | None = None
    world_size: int = 1
    # Weights a new run starts from (fine-tuning: fresh optimiser, step 0); None: random init.
    init_from: str | None = None
    # Extra weight on the pixels that changed since the previous true frame (W in 1 + W*moved):
    # a pushed object is a few dozen of 4,096 pixels, and a plain L2 loss barely sees
    # whether the model moved it, which is all a pixel-goal planner asks of the model.
    motion_weight: float = 0.0
    # torch.compile the forward pass and losses (inductor; the backward is compiled with it).
    # Not a resume key: a run may be resumed with or without it (same numbers to float rounding).
    compile: bool = False
    # Also keep the weights of every N-th step as snapshots/model-STEP.pt (0: only the latest),
    # for choosing among them by closed loop afterwards. Not a resume key.
    keep_weights_every: int = 0

    def __post_init__(self) -> None:
        for name in ("steps", "batch", "checkpoint_every", "val_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if not isinstance(self.seq_len, int) or self.seq_len <= CONTEXT_FRAMES:
            raise ValueError(f"seq_len must be an integer > {CONTEXT_FRAMES}, got {self.seq_len!r}")
        if not self.lr > 0 or not math.isfinite(self.lr):
            raise ValueError(f"lr must be positive, got {self.lr!r}")
        if not self.ss_k > 0:
            raise ValueError(f"ss_k must be positive (or inf), got {self.ss_k!r}")
        if not self.state_loss_weight >= 0:
            raise ValueError(f"state_loss_weight must be >= 0, got {self.state_loss_weight!r}")
        if not isinstance(self.keep_weights_every, int) or self.keep_weights_every < 0:
            raise ValueError(f"keep_weights_every must be an integer >= 0, got {self.keep_weights_every!r}")
        if not (math.isfinite(self.motion_weight) and self.motion_weight >= 0):
            raise ValueError(f"motion_weight must be a finite value >= 0, got {self.motion_weight!r}")
        if self.workers < 0 or self.val_sequences < 0:
            raise ValueError("workers and val_sequences must be >= 0")
        if self.max_minutes is not None and not self.max_minutes > 0:
            raise ValueError(f"max_minutes must be positive, got {self.max_minutes!r}")


# ---------------------------------------------------------------- determinism helpers


def derived_seed(*parts: int) -> int:
    """A 63-bit seed from several integers (numpy's SeedSequence mixes them well)."""
    return int(np.random.SeedSequence([int(p) & 0xFFFFFFFF for p in parts]).generate_state(2, np.uint64)[0] >> 1)


def global_batch_indices(step: int, num_items: int, global_batch: int, seed: int) -> list[int]:
    """Item indices of training step `step`: epochs are seeded permutations, each cut into
    num_items // global_batch batches (the remainder of an epoch is skipped)."""
    per_epoch = num_items // global_batch
    epoch, offset = divmod(step, per_epoch)
    return epoch_permutation(num_items, seed, epoch)[offset * global_batch : (offset + 1) * global_batch]


@functools.lru_cache(maxsize=2)
def epoch_permutation(num_items: int, seed: int, epoch: int) -> list[int]:
    """The seeded item order of one epoch; kept, because every step of the epoch reads it."""
    gen = torch.Generator().manual_seed(derived_seed(seed, 1, epoch))
    return torch.randperm(num_items, generator=gen).tolist()


class StepBatchSampler:
    """Yields this rank's slice of the global batch for steps start … stop−1."""

    def __init__(self, start: int, stop: int, num_items: int, batch: int, rank: int, world: int, seed: int) -> None:
        if num_items < batch * world:
            raise ValueError(f"the training set has {num_items} sequences, fewer than one global batch ({batch * world})")
        self.start, self.stop = start, stop
        self.num_items, self.batch, self.rank, self.world, self.seed = num_items, batch, rank, world, seed

    def __len__(self) -> int:
        return self.stop - self.start

    def __iter__(self) -> Iterator[list[int]]:
        for step in range(self.start, self.stop):
            idx = global_batch_indices(step, self.num_items, self.batch * self.world, self.seed)
            yield idx[self.rank * self.batch : (self.rank + 1) * self.batch]


def rng_snapshot() -> dict[str, Any]:
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
        "python": list(random.getstate()[1]),
    }


def rng_restore(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"]))
    random.setstate((3, tuple(state["python"]), None))


# ---------------------------------------------------------------- data


def to_batch(sample: dict[str, Any], device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    # non_blocking: the loader pins its batches for CUDA, so the copies overlap the step.
    images = torch.as_tensor(sample["images"])
    if images.dtype == torch.uint8:  # PushDataset.batch(uint8=True): convert where the step runs
        # The float32 copy keeps the view's strides (frame-major, colour last in memory), which
        # is the layout the per-item path has always given the model: same strides, same
        # convolution algorithms, bit-identical training.
        images = images.to(device, non_blocking=True).to(torch.float32).mul_(float(IMAGE_SCALE))
    else:
        images = images.to(device, torch.float32, non_blocking=True)
    states = torch.as_tensor(sample["states"], dtype=torch.float32).to(device, non_blocking=True)
    actions = torch.as_tensor(sample["actions"], dtype=torch.float32).to(device, non_blocking=True)
    return images, states, actions


class TrainingLosses(torch.nn.Module):
    """One training forward: the rollout under scheduled sampling, then (total, image, state)
    losses. A module of its own so that ``vfmpc train --compile`` compiles the forward and
    the losses as one graph; the ground-truth masks come drawn up front
    (``GroundTruthChooser.draw``), so the graph holds no random draws."""

    def __init__(self, net: torch.nn.Module, motion_weight: float, state_loss_weight: float, world: int = 1) -> None:
        super().__init__()
        self.net = net
        self.motion_weight = motion_weight
        self.state_loss_weight = state_loss_weight
        self.world = world

    def forward(self, images: torch.Tensor, states: torch.Tensor, actions: torch.Tensor,
                ground_truth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        outputs = self.net(images, states, actions, ground_truth)
        pred_images = torch.stack([o.image for o in outputs], dim=1)
        pred_states = torch.stack([o.state for o in outputs], dim=1)
        image_loss = torch.mean((pred_images - images[:, CONTEXT_FRAMES:]) ** 2)
        state_loss = torch.mean((pred_states - states[:, CONTEXT_FRAMES:]) ** 2)
        fit_loss = image_loss
        if self.motion_weight > 0:
            fit_loss = weighted_image_loss(pred_images, images, self.motion_weight, self.world)
        return fit_loss + self.state_loss_weight * state_loss, image_loss, state_loss


MOVED_THRESHOLD = 0.02  # per channel, images in [0, 1]: above render noise, below any real move


def moved_pixels(images: torch.Tensor) -> torch.Tensor:
    """[B, T-2, 1, H, W] float: 1 where a predicted frame's true pixel differs from the true
    frame before it (where something moved to or from), from images [B, T, 3, H, W]."""
    change = (images[:, CONTEXT_FRAMES:] - images[:, CONTEXT_FRAMES - 1:-1]).abs().amax(dim=2, keepdim=True)
    return (change > MOVED_THRESHOLD).to(images.dtype)


def weighted_image_loss(pred_images: torch.Tensor, images: torch.Tensor, motion_weight: float,
                        world: int = 1) -> torch.Tensor:
    """The image MSE with each pixel weighted by ``1 + motion_weight * moved`` (``moved_pixels``),
    normalised by the total weight. Under DDP (``world`` > 1) the normaliser is summed over
    all ranks, so that the averaged gradients equal one process's on the whole batch."""
    squared = (pred_images - images[:, CONTEXT_FRAMES:]) ** 2
    weight = 1.0 + motion_weight * moved_pixels(images)
    total = torch.sum(weight).detach() * squared.shape[2]
    if world > 1:
        dist.all_reduce(total)
        return world * torch.sum(squared * weight) / total
    return torch.sum(squared * weight) / total


def infer_model_dims(dataset: Dataset) -> tuple[int, int, int]:
    """(image_size, action_dim, state_dim) from the first sequence of a dataset."""
    if len(dataset) == 0:  # type: ignore[arg-type]
        raise ValueError("the dataset is empty")
    item = dataset[0]
    images, actions, states = np.asarray(item["images"]), np.asarray(item["actions"]), np.asarray(item["states"])
    if images.ndim != 4 or images.shape[1] != 3 or images.shape[2] != images.shape[3]:
        raise ValueError(f"dataset images must be [L, 3, h, h], got {images.shape}")
    return int(images.shape[2]), int(actions.shape[-1]), int(states.shape[-1])


# ---------------------------------------------------------------- distributed


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def active(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed() -> Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    dist.init_process_group(backend=backend)
    return Dist(rank=dist.get_rank(), world=dist.get_world_size(), local_rank=int(os.environ.get("LOCAL_RANK", "0")))


def exit_ddp_worker() -> NoReturn:
    """End a finished torchrun worker without interpreter finalisation. A gloo worker thread
    may still be releasing the last collective's work, whose tensors have Python objects, while
    the interpreter finalises; taking the GIL then ends that thread inside a C++ destructor and
    std::terminate aborts the process (SIGABRT after a finished run; pytorch/pytorch#179291;
    docs/HISTORY.md). Every file this run writes is closed or renamed into place before this
    is called."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def parameter_digest(model: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for name, p in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(p.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------- logging


class CsvLog:
    """Append-only CSV of per-step losses and validation metrics; on resume the rows after
    the checkpoint's step are dropped, so the file reads as one uninterrupted run."""

    def __init__(self, path: Path, resume_step: int | None) -> None:
        self.path = path
        rows: list[dict[str, str]] = []
        if resume_step is not None and path.exists():
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if r.get("step") and int(r["step"]) <= resume_step]
        with atomic_write(path) as tmp, open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=LOG_FIELDS)
            writer.writeheader()
            writer.writerows(rows)
        self.file = open(path, "a", newline="")
        self.writer = csv.DictWriter(self.file, fieldnames=LOG_FIELDS)

    def write(self, row: dict[str, Any]) -> None:
        self.writer.writerow({k: ("" if row.get(k) is None else row[k]) for k in LOG_FIELDS})
        self.file.flush()

    def close(self) -> None:
        self.file.close()


def tensorboard_writer() -> Any:
    """torch's TensorBoard ``SummaryWriter`` class; an ``InputError`` saying how to install
    the optional package where it is missing (``pip install 'vfmpc[tensorboard]'``)."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise InputError("--tensorboard: the tensorboard package is not installed "
                         "(pip install 'vfmpc[tensorboard]')") from None
    return SummaryWriter


def open_tensorboard(out: Path) -> Any:
    """A TensorBoard writer logging into ``out/tensorboard``."""
    return tensorboard_writer()(str(out / "tensorboard"))


# ---------------------------------------------------------------- validation


def validate(model: CDNA, val_set: Dataset | None, settings: TrainSettings, device: torch.device) -> dict[str, float]:
    if val_set is None or settings.val_sequences == 0 or len(val_set) == 0:  # type: ignore[arg-type]
        return {}
    n = min(settings.val_sequences, len(val_set))  # type: ignore[arg-type]
    loader = DataLoader(torch.utils.data.Subset(val_set, range(n)), batch_size=32, shuffle=False, num_workers=0)
    scores = {"mse": [], "psnr": [], "copy": [], "ssim": []}
    was_training = model.training
    model.eval()
    for sample in loader:
        s = score_rollout(model, *to_batch(sample, device))
        h = min(3, s.model_psnr.shape[1])
        scores["mse"].append(s.model_mse.mean(dim=1))
        scores["psnr"].append(s.model_psnr[:, :h].mean(dim=1))
        scores["copy"].append(s.copy_psnr[:, :h].mean(dim=1))
        scores["ssim"].append(s.model_ssim[:, :h].mean(dim=1))
    model.train(was_training)
    mean = {k: float(torch.cat(v).mean()) for k, v in scores.items()}
    return {"val_mse": mean["mse"], "val_psnr_h3": mean["psnr"], "val_copy_psnr_h3": mean["copy"], "val_ssim_h3": mean["ssim"]}


# ---------------------------------------------------------------- training


@dataclass
class TrainResult:
    step: int  # steps completed
    finished: bool  # False when stopped by max_minutes
    last_loss: float
    first_loss: float | None
    val: dict[str, float]
    elapsed_s: float


def _settings_dict(settings: TrainSettings) -> dict[str, Any]:
    d = dataclasses.asdict(settings)
    d["ss_k"] = float(d["ss_k"])
    return d


def _check_model_config(payload: dict[str, Any], config: CDNAConfig, source: str) -> None:
    """Weights from ``source`` fit this run only if they were trained with its model config."""
    if payload["config"] != config:
        raise CheckpointError(
            f"{source}: model config {payload['config'].to_dict()} differs from this run's {config.to_dict()}"
        )


@dataclass
class TrainingRun:
    """A run in progress: where it writes, the model (and its DDP wrapper), the optimiser and
    the step reached. ``setup_run`` makes one; ``train_step`` advances it one optimiser step;
    ``save_checkpoint`` writes it out."""

    out: Path
    config: CDNAConfig
    settings: TrainSettings
    ranks: Dist
    device: torch.device
    model: CDNA
    net: torch.nn.Module  # the model, or its DistributedDataParallel wrapper
    optimiser: torch.optim.Optimizer
    step: int = 0
    start_step: int = 0  # where this process started (a resumed run: the checkpoint's step)
    elapsed_before: float = 0.0  # training seconds of the runs before a resume
    losses: torch.nn.Module | None = None  # TrainingLosses over `net`, compiled with settings.compile


@dataclass(frozen=True)
class StepLosses:
    loss: float  # what was minimised: fit loss + state_loss_weight * state loss
    image_loss: float  # plain image MSE (the fit loss unless motion_weight > 0)
    state_loss: float


def setup_run(
    out_dir: str | os.PathLike[str],
    config: CDNAConfig,
    settings: TrainSettings,
    resume: bool = False,
    device: str | torch.device | None = None,
    ranks: Dist | None = None,
) -> TrainingRun:
    """A new run (random weights, or ``settings.init_from``'s), or with ``resume`` the run
    saved in ``out_dir``'s checkpoint, whose settings must agree with ``settings``."""
    ranks = ranks or Dist()
    if settings.world_size != ranks.world:
        raise ValueError(f"settings.world_size {settings.world_size} differs from the process group ({ranks.world})")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if device is None and ranks.active and torch.cuda.is_available():
        device = f"cuda:{ranks.local_rank}"
    dev = choose_device(device)
    if ranks.main:  # what a killed run left: temporary files, a half-written step
        prepare_run_dir(out, (CHECKPOINT_NAME, WEIGHTS_NAME))
    torch.manual_seed(settings.seed)
    model = CDNA(config).to(dev)
    optimiser = torch.optim.Adam(model.parameters(), lr=settings.lr)
    run = TrainingRun(out, config, settings, ranks, dev, model, model, optimiser)
    if settings.init_from is not None and not resume:
        init_path = resolve_checkpoint(settings.init_from)
        init = read_checkpoint(init_path)
        trained = init["config"]
        if trained.num_masks < config.num_masks and dataclasses.replace(trained, num_masks=config.num_masks) == config:
            # more masks than the trained model: start from its prediction (see split_masks)
            gen = torch.Generator().manual_seed(derived_seed(settings.seed, 3))
            init = {**init, "config": config,
                    "model": split_masks(init["model"], trained, config.num_masks, gen)}
        elif trained.transform != config.transform:
            # another transform (a DNA from a CDNA's features): the trunk is copied, the heads start fresh
            try:
                init = {**init, "config": config,
                        "model": transfer_trunk(init["model"], trained, config, model.state_dict())}
            except ValueError as err:
                raise CheckpointError(f"init_from: {init_path}: {err}") from None
        _check_model_config(init, config, f"init_from: {init_path}")
        load_model_state(model, init["model"], init_path)  # copies into the tensors on `dev`
    if resume:
        _restore_checkpoint(run, out / CHECKPOINT_NAME)
    if ranks.active:
        run.net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    run.losses = TrainingLosses(run.net, settings.motion_weight, settings.state_loss_weight, ranks.world)
    if settings.compile:
        if ranks.main:
            print("vfmpc train: compiling the training step (torch.compile; minutes on a 2-core CPU the first "
                  "time, then from inductor's cache)", file=sys.stderr)
        run.losses = torch.compile(run.losses, options=dict(CPU_KERNEL_CONFIGS))  # type: ignore[assignment]
    return run


def _restore_checkpoint(run: TrainingRun, ckpt_path: Path) -> None:
    if not ckpt_path.exists():
        raise InputNotFoundError(f"--resume: no checkpoint at {ckpt_path} (start the run without --resume)")
    payload = read_checkpoint(ckpt_path)
    if "optimizer" not in payload or "step" not in payload or "train" not in payload:
        raise CheckpointError(f"{ckpt_path}: a weights-only checkpoint cannot be resumed from")
    _check_model_config(payload, run.config, str(ckpt_path))
    now = _settings_dict(run.settings)
    saved = {**RESUME_DEFAULTS, **payload["train"]}
    diff = [f"{k}: checkpoint {saved.get(k)!r} vs now {now[k]!r}" for k in RESUME_KEYS if saved.get(k) != now[k]]
    if diff:
        raise CheckpointError(f"{ckpt_path}: training settings differ from the checkpoint ({'; '.join(diff)})")
    load_model_state(run.model, payload["model"], ckpt_path)
    try:
        run.optimiser.load_state_dict(payload["optimizer"])
    except (ValueError, KeyError) as e:
        raise CheckpointError(f"{ckpt_path}: optimiser state does not fit the model ({e})") from e
    run.step = run.start_step = int(payload["step"])
    run.elapsed_before = float(payload.get("elapsed_s", 0.0))
    rng_restore(payload["rng"])


def train_step(run: TrainingRun, images: torch.Tensor, states: torch.Tensor, actions: torch.Tensor) -> StepLosses:
    """One optimiser step on this rank's batch (tensors on ``run.device``); the scheduled
    sampling draws come from a generator seeded by (seed, step, rank), so a resumed run
    repeats them exactly."""
    settings = run.settings
    if images.shape[1] != settings.seq_len:
        raise ValueError(f"dataset sequences have {images.shape[1]} frames, settings.seq_len is {settings.seq_len}")
    gen = torch.Generator().manual_seed(derived_seed(settings.seed, 2, run.step, run.ranks.rank))
    chooser = GroundTruthChooser(images.shape[0], run.step, settings.ss_k, gen, run.device)
    losses = run.losses if run.losses is not None else TrainingLosses(run.net, settings.motion_weight, settings.state_loss_weight, run.ranks.world)
    loss, image_loss, state_loss = losses(images, states, actions, chooser.draw(settings.seq_len))
    if not torch.isfinite(loss):
        raise FloatingPointError(f"non-finite loss at step {run.step}")
    run.optimiser.zero_grad(set_to_none=True)
    loss.backward()
    run.optimiser.step()
    run.step += 1
    return StepLosses(float(loss.detach()), float(image_loss.detach()), float(state_loss.detach()))


def save_checkpoint(run: TrainingRun, elapsed: float) -> None:
    """The full training state (``checkpoint.pt``, what ``--resume`` reads) and the weights
    (``model.pt``, what ``load_predictor`` reads); written by the main rank only."""
    if not run.ranks.main:
        return
    training = {
        "format": FORMAT,
        "version": VERSION,
        "config": run.config.to_json(),
        "model": {k: v.detach().cpu() for k, v in run.model.state_dict().items()},
        "optimizer": run.optimiser.state_dict(),
        "step": run.step,
        "elapsed_s": elapsed,
        "train": _settings_dict(run.settings),
        "rng": rng_snapshot(),
    }
    # Both files of one step, switched together: a kill never leaves them disagreeing.
    weights = weights_payload(run.config, run.model.state_dict())
    save_run_state(run.out, run.step, {CHECKPOINT_NAME: training, WEIGHTS_NAME: weights})
    keep = run.settings.keep_weights_every
    if keep and run.step % keep == 0:
        atomic_torch_save(weights, snapshot_path(run.out, run.step))


def snapshot_path(out: str | os.PathLike[str], step: int) -> Path:
    """Where ``--keep-weights-every`` keeps the weights of ``step``."""
    return Path(out) / SNAPSHOT_DIR / f"model-{step:08d}.pt"


def log_row(run: TrainingRun, losses: StepLosses, batch: int, elapsed: float, per_epoch: int) -> dict[str, Any]:
    """The ``log.csv`` row of the step just taken (validation columns are added by the caller)."""
    return {
        "step": run.step, "epoch": (run.step - 1) // per_epoch, "loss": f"{losses.loss:.6g}",
        "image_loss": f"{losses.image_loss:.6g}", "state_loss": f"{losses.state_loss:.6g}",
        "train_psnr": f"{10 * math.log10(1 / max(losses.image_loss, 1e-10)):.4f}",
        "ground_truth_fraction": f"{ground_truth_count(batch, run.step - 1, run.settings.ss_k) / batch:.4f}",
        "lr": run.settings.lr, "elapsed_s": f"{elapsed:.1f}",
    }


def validation_due(run: TrainingRun) -> bool:
    return run.step % run.settings.val_every == 0 or run.step == run.settings.steps


def checkpoint_due(run: TrainingRun, stop: bool) -> bool:
    keep = run.settings.keep_weights_every  # a kept snapshot is written with a checkpoint
    return (run.step % run.settings.checkpoint_every == 0 or run.step == run.settings.steps or stop
            or bool(keep and run.step % keep == 0))


def _recorded_init(config_path: Path) -> str | None:
    """The ``init_from`` an earlier sitting of this run recorded in its config.json (None: none
    recorded, or no readable file)."""
    try:
        return json.loads(config_path.read_text())["train"].get("init_from")
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None


def write_summary(run: TrainingRun, finished: bool, last_loss: float, val: dict[str, float], elapsed: float) -> None:
    """``summary.json`` (main rank): the final step and loss, and every rank's parameter
    digest (equal digests: the DDP replicas stayed in sync)."""
    digest = parameter_digest(run.model)
    digests = [digest]
    if run.ranks.active:
        digests = [None] * run.ranks.world  # type: ignore[list-item]
        dist.all_gather_object(digests, digest)
    if run.ranks.main:
        write_json_atomic(run.out / SUMMARY_NAME, {
            "step": run.step, "finished": finished,
            "last_loss": last_loss if math.isfinite(last_loss) else None,  # None: no step taken (strict JSON)
            "val": val,
            "world_size": run.ranks.world, "rank_parameter_sha256": digests, "elapsed_s": elapsed})


def train(
    out_dir: str | os.PathLike[str],
    config: CDNAConfig,
    settings: TrainSettings,
    train_set: Dataset,
    val_set: Dataset | None = None,
    resume: bool = False,
    device: str | torch.device | None = None,
    progress: bool = True,
    ranks: Dist | None = None,
    tensorboard: bool = False,
) -> TrainResult:
    """Train (or continue training) into `out_dir`; returns after `settings.steps` steps or
    when `max_minutes` of wall time have passed (a checkpoint is written either way).
    ``tensorboard``: also log the losses and validation scores to `out_dir`/tensorboard."""
    run = setup_run(out_dir, config, settings, resume=resume, device=device, ranks=ranks)
    ranks, dev, out = run.ranks, run.device, run.out
    log = CsvLog(out / LOG_NAME, run.start_step if resume else None) if ranks.main else None
    board = open_tensorboard(out) if tensorboard and ranks.main else None
    if ranks.main:
        recorded = _settings_dict(settings)
        if resume and settings.init_from is None:  # a resumed fine-tune still started from its --init weights
            recorded["init_from"] = _recorded_init(out / "config.json")
        write_json_atomic(out / "config.json", {"model": config.to_dict(), "train": recorded,
                                                "parameters": count_parameters(run.model)})

    sampler = StepBatchSampler(run.start_step, settings.steps, len(train_set), settings.batch, ranks.rank, ranks.world, settings.seed)  # type: ignore[arg-type]
    loader: Any
    if settings.workers == 0 and hasattr(train_set, "batch"):
        # One gather per batch, frames kept uint8 until they are on the device (PushDataset.batch).
        loader = (train_set.batch(indices, uint8=True) for indices in sampler)  # type: ignore[attr-defined]
    else:
        loader = DataLoader(train_set, batch_sampler=sampler, num_workers=settings.workers,
                            persistent_workers=False, pin_memory=dev.type == "cuda")
    bar = None
    if progress and ranks.main:
        from tqdm import tqdm

        bar = tqdm(total=settings.steps, initial=run.start_step, desc="train", unit="step", dynamic_ncols=True)

    t0 = time.monotonic()
    first_loss: float | None = None
    last_loss = float("nan")
    val: dict[str, float] = {}
    per_epoch = len(train_set) // (settings.batch * ranks.world)  # type: ignore[arg-type]
    finished = True
    run.model.train()
    try:
        for sample in loader:
            images, states, actions = to_batch(sample, dev)
            losses = train_step(run, images, states, actions)
            last_loss = losses.loss
            first_loss = last_loss if first_loss is None else first_loss
            elapsed = run.elapsed_before + time.monotonic() - t0
            row = log_row(run, losses, images.shape[0], elapsed, per_epoch)
            if validation_due(run):
                if ranks.main:
                    val = validate(run.model, val_set, settings, dev)
                    row.update({k: f"{v:.6g}" for k, v in val.items()})
                if ranks.active:
                    dist.barrier()
            if log is not None:
                log.write(row)
            if board is not None:
                for key in ("loss", "image_loss", "state_loss", *val.keys()):
                    if row.get(key) not in (None, ""):
                        board.add_scalar(key, float(row[key]), run.step)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{last_loss:.5f}", **({"val_psnr": f"{val['val_psnr_h3']:.2f}"} if "val_psnr_h3" in val else {}))

            stop = settings.max_minutes is not None and elapsed - run.elapsed_before > settings.max_minutes * 60
            if ranks.active:  # every rank must stop at the same step
                flag = torch.tensor([1.0 if stop else 0.0])
                dist.all_reduce(flag)
                stop = bool(flag.item() > 0)
            if checkpoint_due(run, stop):
                save_checkpoint(run, elapsed)
            if stop and run.step < settings.steps:
                finished = False
                break
    finally:
        if bar is not None:
            bar.close()
        if log is not None:
            log.close()
        if board is not None:
            board.close()

    if run.step == run.start_step:  # nothing to do (already at settings.steps); keep files consistent
        save_checkpoint(run, run.elapsed_before)
    elapsed = run.elapsed_before + time.monotonic() - t0
    write_summary(run, finished, last_loss, val, elapsed)
    return TrainResult(step=run.step, finished=finished, last_loss=last_loss, first_loss=first_loss, val=val,
                       elapsed_s=run.elapsed_before + time.monotonic() - t0)


# ---------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="directory of collected HDF5 shards (vfmpc collect --out)")
    parser.add_argument("--out", required=True, help="run directory: checkpoint.pt, model.pt, log.csv")
    parser.add_argument("--steps", type=int, required=True, help="total optimiser steps (including resumed ones)")
    parser.add_argument("--batch", type=int, default=16, help="sequences per step and process")
    parser.add_argument("--seq-len", type=int, default=10, help="frames per training sequence: 2 context + predicted")
    parser.add_argument("--width", type=float, default=1.0, help="multiplier of the conv-LSTM widths 32,32,64,64,128,64,32")
    parser.add_argument("--transform", choices=("cdna", "dna"), default="cdna",
                        help="how the model moves pixels: CDNA kernels shared over the image, or DNA per-pixel kernels")
    parser.add_argument("--num-masks", type=int, default=5,
                        help="C, the CDNA's kernel-transformed copies; with --init from a "
                        "model with fewer, its channels are split so training starts from its prediction")
    parser.add_argument("--kernel-norm", choices=("relu", "softmax"), default="relu",
                        help="how the transform kernels are normalised to sum to one")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    parser.add_argument("--init", default=None, metavar="CHECKPOINT",
                        help="start a new run from these weights (a path or 'default'): fine-tuning with a "
                        "fresh optimiser from step 0; the model flags must match them, except that "
                        "--transform dna from a CDNA copies its conv-LSTM trunk and starts the DNA head fresh")
    parser.add_argument("--seed", type=int, default=0, help="seed of the initial weights, data order and sampling")
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate")
    parser.add_argument("--ss-k", type=float, default=400.0,
                        help="scheduled-sampling k of k/(k+exp(step/k)); 'inf' always feeds the ground truth")
    parser.add_argument("--state-loss-weight", type=float, default=0.1,
                        help="weight of the pusher-state L2 loss beside the image loss")
    parser.add_argument("--motion-weight", type=float, default=0.0,
                        help="W: pixels that changed since the previous true frame weigh 1+W in the "
                        "image loss (0: plain L2)")
    parser.add_argument("--checkpoint-every", type=int, default=200, help="steps between checkpoints")
    parser.add_argument("--keep-weights-every", type=int, default=0, metavar="N",
                        help="also keep the weights of every N-th step as OUT/snapshots/model-STEP.pt "
                        "(for choosing a checkpoint by closed loop afterwards; 0: only the latest)")
    parser.add_argument("--val-every", type=int, default=200, help="steps between validations")
    parser.add_argument("--val-sequences", type=int, default=128, help="validation sequences scored at each validation")
    parser.add_argument("--val-fraction", type=float, default=0.1, help="episodes held out for validation")
    parser.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    parser.add_argument("--no-in-memory", action="store_true", help="read frames from the shards per window "
                        "instead of loading all images up front")
    parser.add_argument("--max-minutes", type=float, default=None, help="stop (with a checkpoint) after this much wall time")
    parser.add_argument("--device", default=None, help="cpu, cuda, cuda:1 … (unset: CUDA when available)")
    parser.add_argument("--compile", action="store_true", help="torch.compile the training step (faster steps "
                        "after a compile of minutes on a 2-core CPU, cached by inductor; see benches/model_speed.py)")
    parser.add_argument("--tensorboard", action="store_true",
                        help="also log the losses and validation scores to OUT/tensorboard "
                        "(needs pip install 'vfmpc[tensorboard]')")
    parser.add_argument("--quiet", "--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from vfmpc.data import PushDataset
    from vfmpc.data.dataset import frames_per_episode

    ranks = init_distributed()
    succeeded = False
    try:
        if ranks.active and "VFMPC_THREADS" not in os.environ and not torch.cuda.is_available():
            torch.set_num_threads(max(1, (os.cpu_count() or 1) // int(os.environ.get("LOCAL_WORLD_SIZE", ranks.world))))
        with user_input():
            configure_threads()
            settings = TrainSettings(
                steps=args.steps, batch=args.batch, seq_len=args.seq_len, lr=args.lr, seed=args.seed, ss_k=args.ss_k,
                state_loss_weight=args.state_loss_weight, checkpoint_every=args.checkpoint_every,
                val_every=args.val_every, val_sequences=args.val_sequences, workers=args.workers,
                max_minutes=args.max_minutes, world_size=ranks.world, init_from=args.init,
                motion_weight=args.motion_weight, compile=args.compile,
                keep_weights_every=args.keep_weights_every,
            )
            choose_device(args.device)
            if args.tensorboard:  # before loading the data: fail fast without the package
                tensorboard_writer()
            if args.init is not None:
                resolve_checkpoint(args.init)
            if args.resume and not (Path(args.out) / CHECKPOINT_NAME).is_file():  # before loading the data
                raise InputNotFoundError(f"--resume: no checkpoint at {Path(args.out) / CHECKPOINT_NAME} "
                                         "(start the run without --resume)")
            frames = frames_per_episode(args.data, "--data")
            if args.seq_len > frames:
                raise InputError(f"--seq-len: {args.seq_len} frames per sequence, but the episodes in {args.data} "
                                 f"have {frames}")
            # Training windows start at every frame; validation takes non-overlapping windows.
            train_set = PushDataset(args.data, args.seq_len, split="train", val_fraction=args.val_fraction,
                                    in_memory=not args.no_in_memory)
            val_set = (PushDataset(args.data, args.seq_len, split="val", val_fraction=args.val_fraction,
                                   stride=args.seq_len) if args.val_fraction > 0 else None)
            image_size, action_dim, state_dim = infer_model_dims(train_set)
            config = CDNAConfig(image_size=image_size, action_dim=action_dim, state_dim=state_dim, width=args.width,
                                transform=args.transform, kernel_norm=args.kernel_norm,
                                num_masks=args.num_masks)
        if ranks.main:
            print(f"vfmpc train: {len(train_set)} training sequences, {len(val_set) if val_set is not None else 0} "
                  f"validation, {count_parameters(CDNA(config))} parameters, {torch.get_num_threads()} threads, "
                  f"world size {ranks.world}", file=sys.stderr)
        result = train(args.out, config, settings, train_set, val_set, resume=args.resume, device=args.device,
                       progress=not args.quiet, ranks=ranks, tensorboard=args.tensorboard)
        if ranks.main:
            status = "done" if result.finished else "stopped at the time limit (resume with --resume)"
            val = ", ".join(f"{k}={v:.4g}" for k, v in result.val.items())
            loss = f"loss {result.last_loss:.5g}" if math.isfinite(result.last_loss) else "no step taken"
            print(f"vfmpc train: {status} at step {result.step}, {loss}"
                  f"{', ' + val if val else ''}; {result.elapsed_s / 60:.1f} min", file=sys.stderr)
        succeeded = True
        return 0
    finally:
        if ranks.active:
            if succeeded:
                dist.barrier()  # no rank tears down while another still saves or gathers
            dist.destroy_process_group()
            if succeeded:
                exit_ddp_worker()


def main(argv: Sequence[str] | None = None) -> int:
    """The entry ``torchrun`` starts (``python -m vfmpc.model.train``): the same options and the
    same one-line errors as ``vfmpc train``."""
    from vfmpc.errors import UserError, one_line

    parser = argparse.ArgumentParser(prog="python -m vfmpc.model.train", description=__doc__.split("\n")[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except UserError as exc:
        print(f"{parser.prog}: error: {one_line(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
