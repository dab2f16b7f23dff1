"""vfmpc.score_cdna against the dense torch reference, on the same inputs, in one run.

The reference is what a planner does without the Rust core: propagate the P one-hot maps of
all M samples over the full image with F.conv2d (per-sample kernels via groups=M) and the
mask mix, in float32, then read the log-probability at the goals. Both paths score the same
inputs; the script checks that the scores agree, then prints both times (best of --repeats),
their ratio, the Rust time on torch-allocated copies of the inputs, and the 1- vs 2-thread
times of the Rust kernel.

    .venv/bin/python benches/compare_torch.py [--samples 1000] [--repeats 5]
"""
from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
import torch
import torch.nn.functional as F

import vfmpc


def make_inputs(m: int, steps: int, c: int, k: int, size: int, seed: int):
    rng = np.random.default_rng(seed)
    kernels = rng.random((m, steps, c, k, k), dtype=np.float32)
    kernels /= kernels.sum(axis=(-1, -2), keepdims=True)
    masks = rng.random((m, steps, c + 1, size, size), dtype=np.float32)
    masks /= masks.sum(axis=2, keepdims=True)
    return kernels, masks


def torch_dense_scores(kernels: torch.Tensor, masks: torch.Tensor, pixels: np.ndarray, goals: np.ndarray, eps: float):
    """Full-image float32 propagation of one-hot maps + logprob at the (integer) goals."""
    m, steps, c, k, _ = kernels.shape
    h, w = masks.shape[-2:]
    n_pix = len(pixels)
    x = torch.zeros(n_pix, m, h, w)  # batch P, channels M
    for p, (row, col) in enumerate(pixels.astype(int)):
        x[p, :, row, col] = 1
    for t in range(steps):
        q = F.conv2d(x, kernels[:, t].reshape(m * c, 1, k, k), padding=k // 2, groups=m).reshape(n_pix, m, c, h, w)
        x = masks[None, :, t, 0] * x + (masks[None, :, t, 1:] * q).sum(2)
    rows, cols = goals.astype(int).T
    probs = x[torch.arange(n_pix), :, rows, cols]  # [P, M]
    return torch.log(probs.double() + eps).sum(0).numpy()


def best_time(fn, repeats: int) -> tuple[float, object]:
    best, result = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - start)
    return best, result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--horizon", type=int, default=3)
    parser.add_argument("--masks", type=int, default=5, help="C, kernel-transformed channels")
    parser.add_argument("--kernel", type=int, default=5)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    kernels, masks = make_inputs(args.samples, args.horizon, args.masks, args.kernel, args.size, args.seed)
    pixels = np.array([[20.0, 30.0], [40.0, 10.0]]) * (args.size / 64)
    pixels = pixels.round()
    goals = pixels + np.array([[2.0, 3.0], [-2.0, 2.0]])
    eps = 1e-12
    cores = os.cpu_count()
    print(f"M={args.samples} H={args.horizon} P={len(pixels)} {args.size}x{args.size} C={args.masks} k={args.kernel}; "
          f"{platform.processor() or platform.machine()}, {cores} cores, torch {torch.__version__} "
          f"({torch.get_num_threads()} threads), vfmpc {vfmpc.__version__} ({vfmpc.num_threads()} threads)")

    kt, mt = torch.from_numpy(kernels), torch.from_numpy(masks)
    with torch.inference_mode():
        torch_dense_scores(kt, mt, pixels, goals, eps)  # warm-up
        t_torch, ref = best_time(lambda: torch_dense_scores(kt, mt, pixels, goals, eps), args.repeats)

    def ours():
        return vfmpc.score_cdna(kernels, masks, pixels, goals, eps=eps)

    ours()
    t_ours, scores = best_time(ours, args.repeats * 4)
    np.testing.assert_allclose(scores, ref, rtol=1e-4, atol=1e-4)

    # The same values in memory allocated by torch (what a model's .numpy() outputs are):
    # here numpy's large arrays get transparent huge pages and torch's do not, and with
    # 4 KiB pages the scattered window reads cost many more TLB misses.
    kernels_t, masks_t = kt.clone().numpy(), mt.clone().numpy()
    vfmpc.score_cdna(kernels_t, masks_t, pixels, goals, eps=eps)
    t_torch_mem, _ = best_time(lambda: vfmpc.score_cdna(kernels_t, masks_t, pixels, goals, eps=eps), args.repeats * 4)

    default_threads = vfmpc.num_threads()
    per_threads = {}
    try:
        for n in (1, 2):
            vfmpc.set_num_threads(n)
            ours()
            per_threads[n], _ = best_time(ours, args.repeats * 4)
    finally:
        vfmpc.set_num_threads(default_threads)

    print(f"dense torch reference (float32, full image): {t_torch * 1e3:9.2f} ms")
    print(f"vfmpc.score_cdna ({default_threads} threads):          {t_ours * 1e3:9.2f} ms")
    print(f"ratio torch / vfmpc:                         {t_torch / t_ours:9.1f}x")
    print(f"vfmpc.score_cdna, torch-allocated inputs:    {t_torch_mem * 1e3:9.2f} ms "
          f"(ratio {t_torch / t_torch_mem:.1f}x)")
    print(f"vfmpc 1 thread: {per_threads[1] * 1e3:.2f} ms, 2 threads: {per_threads[2] * 1e3:.2f} ms, "
          f"speed-up {per_threads[1] / per_threads[2]:.2f}x")
    print("scores agree with the reference (rtol 1e-4)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
