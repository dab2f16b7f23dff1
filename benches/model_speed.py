"""Speed of the video model on this machine.

1. ``predict_flows`` at M ∈ {20, 40, 200}, H = 3: the shared context (context steps once at
   batch 1, broadcast to M) against the naive batch (context run M times).
2. One training step (forward, backward, Adam) at the default batch of ``vfmpc train``.

Usage: VFMPC_THREADS=2 python benches/model_speed.py [--checkpoint default|PATH] [--repeats 5]
Without a usable checkpoint it times a freshly initialised network of the shipped default's
shape (¼ width, 64×64), which costs the same.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import numpy as np
import torch

from vfmpc.model import CDNA, CDNAConfig, VideoPredictor, load_predictor
from vfmpc.model.cdna import CONTEXT_FRAMES, GroundTruthChooser
from vfmpc.model.predictor import configure_threads


def timed(fn, repeats: int) -> float:
    """Median seconds of `repeats` calls after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_predict(pred: VideoPredictor, ms: list[int], horizon: int, repeats: int) -> list[dict]:
    rng = np.random.default_rng(0)
    size, cfg = pred.image_size, pred.config
    images = rng.integers(0, 256, (CONTEXT_FRAMES, size, size, 3), dtype=np.uint8)
    states = rng.normal(size=(CONTEXT_FRAMES, cfg.state_dim)).astype(np.float32)
    rows = []
    for m in ms:
        actions = rng.uniform(-1, 1, (m, horizon, cfg.action_dim)).astype(np.float32)
        shared = timed(lambda: pred.predict_flows(images, states, actions, share_context=True), repeats)
        naive = timed(lambda: pred.predict_flows(images, states, actions, share_context=False), repeats)
        rows.append({"M": m, "H": horizon, "shared_ms": shared * 1e3, "naive_ms": naive * 1e3, "speedup": naive / shared})
    return rows


def bench_train_step(config: CDNAConfig, batch: int, seq_len: int, repeats: int) -> float:
    torch.manual_seed(0)
    model = CDNA(config)
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    size = config.image_size
    images = torch.rand(batch, seq_len, 3, size, size)
    states = torch.randn(batch, seq_len, config.state_dim)
    actions = torch.rand(batch, seq_len - 1, config.action_dim) * 2 - 1
    gen = torch.Generator().manual_seed(0)

    def step() -> None:
        outs = model(images, states, actions, GroundTruthChooser(batch, 1000, 300.0, gen, torch.device("cpu")))
        pred = torch.stack([o.image for o in outs], dim=1)
        loss = torch.mean((pred - images[:, CONTEXT_FRAMES:]) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return timed(step, repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", default="default")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--horizon", type=int, default=3)
    parser.add_argument("--batch", type=int, default=16, help="training batch (vfmpc train's default)")
    parser.add_argument("--seq-len", type=int, default=10, help="training sequence length (vfmpc train's default)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    threads = configure_threads()
    try:
        pred = load_predictor(args.checkpoint, device="cpu")
        source = str(args.checkpoint)
    except (FileNotFoundError, ValueError):
        pred = VideoPredictor(CDNA(CDNAConfig(width=0.25)), device="cpu")
        source = "fresh ¼-width network"
    print(f"threads={threads} model={source} width={pred.config.width} image={pred.image_size} "
          f"cpu={os.cpu_count()} cores")
    rows = bench_predict(pred, [20, 40, 200], args.horizon, args.repeats)
    print(f"{'M':>5} {'H':>3} {'shared ms':>10} {'naive ms':>10} {'speedup':>8}")
    for r in rows:
        print(f"{r['M']:>5} {r['H']:>3} {r['shared_ms']:>10.1f} {r['naive_ms']:>10.1f} {r['speedup']:>8.2f}")
    step_s = bench_train_step(pred.config, args.batch, args.seq_len, max(2, args.repeats // 2))
    print(f"training step: batch {args.batch} × {args.seq_len} frames: {step_s * 1e3:.0f} ms")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"threads": threads, "model": source, "predict_flows": rows,
                       "train_step_ms": step_s * 1e3, "batch": args.batch, "seq_len": args.seq_len}, f, indent=2)


if __name__ == "__main__":
    main()
