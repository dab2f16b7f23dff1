"""Speed of the video model on this machine, every candidate in one run, printing ratios.

1. ``predict_flows`` (H = 3) for every inference backend (eager, compiled, onnx where
   installed) × model width (the shipped ¼-width checkpoint, a ½-width network) × M (the
   planner's 20 replanning and 40 first-plan samples) × 1 and 2 threads.
2. The shared context against the naive batch (context run M times), eager.
3. One training step (forward, backward, Adam) eager and ``torch.compile``d, at batch 16
   and 32 × widths ¼ and ½.
4. Start-up: ``load_predictor`` + ``prepare`` from a warm cache (what a second ``vfmpc demo``
   pays before planning).
5. The floor: the rollout's floating-point work (``torch.utils.flop_counter``; nearly all of it
   convolution) against a 1-thread SGEMM's rate on this core, i.e. the least time float32
   convolutions can take here, next to the ≤ eager/2 that the 2× target asks for.

Other jobs share the cores, so the candidates are timed in alternation: each round times
every candidate of a cell once (median of ``--repeats`` calls), ratios are taken within a
round, and the table gives the median and the range over ``--rounds`` rounds.

``--bf16`` adds a column that is not a backend: the eager rollout under bfloat16 autocast,
with its largest difference from float32 eager.

Usage: python benches/model_speed.py [--rounds 3] [--repeats 3] [--bf16] [--json out.json]
Artefacts are built into the usual cache (``$VFMPC_CACHE``) the first time: minutes.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time
from typing import Callable

import numpy as np

from vfmpc import __version__ as vfmpc_version  # before torch: vfmpc sets OMP_WAIT_POLICY, read when torch loads
import torch

from vfmpc.model import CDNA, CDNAConfig, VideoPredictor
from vfmpc.model.backends import BACKENDS, CPU_KERNEL_CONFIGS, missing_requirement
from vfmpc.model.cdna import CONTEXT_FRAMES, GroundTruthChooser, apply_cdna_shifted
from vfmpc.model.rollout import FlowRollout, output_names
from vfmpc.model.train import TrainingLosses

HORIZON = 3


def median_call_s(fn: Callable[[], object], repeats: int) -> float:
    return median_call_times(fn, repeats)[0]


def median_call_times(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Median wall and median CPU seconds (this process, all its threads) of a call of `fn`.
    At one thread the CPU time is the work a call costs, whatever share of a core the other
    jobs on the machine leave it; the wall time also counts the waiting."""
    fn()  # warm-up
    walls, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus)


def fmt_range(values: list[float], digits: int = 0) -> str:
    med = statistics.median(values)
    return f"{med:.{digits}f} [{min(values):.{digits}f}–{max(values):.{digits}f}]"


def planning_inputs(cfg: CDNAConfig, m: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (CONTEXT_FRAMES, cfg.image_size, cfg.image_size, 3), dtype=np.uint8)
    states = rng.normal(size=(CONTEXT_FRAMES, cfg.state_dim)).astype(np.float32)
    actions = rng.uniform(-0.5, 0.5, (m, HORIZON, cfg.action_dim)).astype(np.float32)
    return images, states, actions


def models(checkpoint: str) -> dict[str, CDNA]:
    """¼ width: the shipped checkpoint (or a fresh net of its shape); ½ width: a fresh net with
    the same number of masks (the cost does not depend on the weights)."""
    from vfmpc.model.checkpoint import load_model

    try:
        quarter, _ = load_model(checkpoint)
        name = "¼ (shipped)"
    except (FileNotFoundError, ValueError):
        torch.manual_seed(0)
        quarter, name = CDNA(CDNAConfig(width=0.25)), "¼ (fresh)"
    torch.manual_seed(0)
    half = CDNA(dataclasses.replace(quarter.config, width=0.5))
    return {name: quarter, "½ (fresh)": half}


BF16_PROBE = "eager-bf16"


def bfloat16_probe(net: CDNA) -> Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, ...]]:
    """predict_flows' eager rollout under ``torch.autocast(bfloat16)``: convolutions, matmuls
    and the kernel head in bfloat16 (AMX-BF16 where the CPU has it), the rest as autocast
    leaves it. A probe of what reduced precision would buy, not a backend: it differs from
    float32 by about 1e-2 (its largest difference from eager is printed), far outside the
    1e-4 every backend keeps."""
    rollout = FlowRollout(net.eval(), apply_cdna_shifted).eval()

    def run(images: np.ndarray, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, ...]:
        ctx_img = torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(255.0)
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
            outputs = rollout(ctx_img, torch.from_numpy(states), torch.from_numpy(actions))
        return tuple(np.ascontiguousarray(o.float().numpy()) for o in outputs)

    return run


def bench_inference(nets: dict[str, CDNA], backends: list[str], threads: list[int], ms: list[int], rounds: int,
                    repeats: int, bf16: bool = False) -> list[dict]:
    preds: dict[tuple[str, str], VideoPredictor] = {}
    for width, net in nets.items():
        for backend in backends:
            pred = VideoPredictor(net, device="cpu", backend=backend)
            built = pred.prepare(HORIZON, tuple(ms))
            if pred.backend_for(HORIZON) != backend:
                raise SystemExit(f"backend {backend} failed to build (see the warning above)")
            print(f"  {backend:>8} {width}: {'built in %.0f s' % built if built else 'ready'}", flush=True)
            preds[(width, backend)] = pred
    probes = {width: bfloat16_probe(net) for width, net in nets.items()} if bf16 else {}
    if bf16:
        backends = [*backends, BF16_PROBE]
    rows = []
    for n in threads:
        torch.set_num_threads(n)
        for width in nets:
            for m in ms:
                cfg = preds[(width, "eager")].config
                images, states, actions = planning_inputs(cfg, m)
                if bf16 and n == threads[0]:
                    exact = preds[(width, "eager")].predict_flows(images, states, actions)
                    approx = probes[width](images, states, actions)
                    errors = ", ".join(f"{name} {float(np.max(np.abs(a - getattr(exact, name)))):.2g}"
                                       for name, a in zip(output_names(nets[width]), approx))
                    print(f"  {BF16_PROBE} width={width} M={m}: largest difference from eager: {errors}", flush=True)
                calls = {b: (lambda p=preds[(width, b)]: p.predict_flows(images, states, actions)) for b in backends
                         if b != BF16_PROBE}
                if bf16:
                    calls[BF16_PROBE] = lambda f=probes[width]: f(images, states, actions)
                per_round: dict[str, list[float]] = {b: [] for b in backends}
                cpu_round: dict[str, list[float]] = {b: [] for b in backends}
                ratios: dict[str, list[float]] = {b: [] for b in backends}
                cpu_ratios: dict[str, list[float]] = {b: [] for b in backends}
                for _ in range(rounds):
                    now = {b: median_call_times(calls[b], repeats) for b in backends}
                    for b in backends:
                        per_round[b].append(1e3 * now[b][0])
                        cpu_round[b].append(1e3 * now[b][1])
                        ratios[b].append(now["eager"][0] / now[b][0])
                        cpu_ratios[b].append(now["eager"][1] / now[b][1])
                for b in backends:
                    rows.append({"threads": n, "width": width, "M": m, "H": HORIZON, "backend": b,
                                 "ms": per_round[b], "speedup_vs_eager": ratios[b],
                                 "cpu_ms": cpu_round[b], "cpu_speedup_vs_eager": cpu_ratios[b]})
                cells = "  ".join(f"{b} {fmt_range(per_round[b])} ms ({fmt_range(ratios[b], 2)}×)" for b in backends)
                print(f"  threads={n} width={width} M={m} wall: {cells}", flush=True)
                cells = "  ".join(f"{b} {fmt_range(cpu_round[b])} ms ({fmt_range(cpu_ratios[b], 2)}×)" for b in backends)
                print(f"  threads={n} width={width} M={m} cpu:  {cells}", flush=True)
    return rows


def bench_naive(net: CDNA, rounds: int, repeats: int) -> dict:
    pred = VideoPredictor(net, device="cpu", backend="eager")
    images, states, actions = planning_inputs(pred.config, 20)
    shared, naive = [], []
    for _ in range(rounds):
        shared.append(1e3 * median_call_s(lambda: pred.predict_flows(images, states, actions), repeats))
        naive.append(1e3 * median_call_s(lambda: pred.predict_flows(images, states, actions, share_context=False), repeats))
    return {"shared_ms": shared, "naive_ms": naive}


def train_step_fn(config: CDNAConfig, batch: int, seq_len: int, compiled: bool) -> Callable[[], None]:
    torch.manual_seed(0)
    model = CDNA(config)
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    size = config.image_size
    images = torch.rand(batch, seq_len, 3, size, size)
    states = torch.randn(batch, seq_len, config.state_dim)
    actions = torch.rand(batch, seq_len - 1, config.action_dim) * 2 - 1
    gen = torch.Generator().manual_seed(0)
    losses = TrainingLosses(model, motion_weight=0.0, state_loss_weight=0.1)
    forward = torch.compile(losses, options=dict(CPU_KERNEL_CONFIGS)) if compiled else losses  # as vfmpc train --compile

    def step() -> None:
        gt = GroundTruthChooser(batch, 1000, 300.0, gen, torch.device("cpu")).draw(seq_len)
        loss, _, _ = forward(images, states, actions, gt)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


def bench_training(nets: dict[str, CDNA], batches: list[int], seq_len: int, threads: int, rounds: int,
                   repeats: int) -> list[dict]:
    torch.set_num_threads(threads)
    rows = []
    for width, net in nets.items():
        for batch in batches:
            eager = train_step_fn(net.config, batch, seq_len, compiled=False)
            compiled = train_step_fn(net.config, batch, seq_len, compiled=True)
            t0 = time.perf_counter()
            compiled()  # compile (or load from inductor's cache)
            compile_s = time.perf_counter() - t0
            e, c = [], []
            for _ in range(rounds):
                e.append(1e3 * median_call_s(eager, repeats))
                c.append(1e3 * median_call_s(compiled, repeats))
            ratio = [a / b for a, b in zip(e, c)]
            rows.append({"width": width, "batch": batch, "seq_len": seq_len, "threads": threads, "eager_ms": e,
                         "compiled_ms": c, "speedup": ratio, "compile_s": compile_s})
            print(f"  width={width} batch={batch}×{seq_len}: eager {fmt_range(e)} ms, compiled {fmt_range(c)} ms "
                  f"({fmt_range(ratio, 2)}×; first call {compile_s:.0f} s)", flush=True)
    return rows


def bench_startup(checkpoint: str, backend: str) -> float:
    """Seconds for load_predictor + prepare(H=3) in a fresh process, from the warm cache."""
    import subprocess

    code = ("import time; t = time.perf_counter(); from vfmpc.model import load_predictor; "
            f"p = load_predictor({checkpoint!r}, device='cpu', backend={backend!r}); p.prepare({HORIZON}, (40, 20)); "
            "print(time.perf_counter() - t)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def sgemm_gflops(n: int = 1024, repeats: int = 5) -> float:
    """One thread's float32 matrix-multiply rate (best of `repeats`, CPU time): the peak the
    convolutions are held to."""
    torch.set_num_threads(1)
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = min(_cpu_seconds(lambda: a @ b) for _ in range(repeats))
    return 2 * n ** 3 / best / 1e9


def _cpu_seconds(fn: Callable[[], object]) -> float:
    c0 = time.process_time()
    fn()
    return time.process_time() - c0


def rollout_flops(net: CDNA, m: int) -> tuple[float, float]:
    """(all, convolution) GFLOP of one rollout at M=m, H=HORIZON."""
    from torch.utils.flop_counter import FlopCounterMode

    cfg = net.config
    images = torch.rand(CONTEXT_FRAMES, 3, cfg.image_size, cfg.image_size)
    states, actions = torch.randn(CONTEXT_FRAMES, cfg.state_dim), torch.rand(m, HORIZON, cfg.action_dim) * 2 - 1
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        FlowRollout(net.eval(), apply_cdna_shifted)(images, states, actions)
    counts = counter.get_flop_counts()["Global"]
    conv = sum(v for k, v in counts.items() if "convolution" in str(k))
    return counter.get_total_flops() / 1e9, conv / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", default="default")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--samples", default="20,40", help="M values (the planner's replan and first-plan sizes)")
    parser.add_argument("--train-batches", default="16,32")
    parser.add_argument("--train-threads", type=int, default=2)
    parser.add_argument("--seq-len", type=int, default=10, help="training sequence length (vfmpc train's default)")
    parser.add_argument("--train-widths", default="¼,½", help="which of the two models to time training for")
    parser.add_argument("--skip-training", action="store_true")
    parser.add_argument("--skip-inference", action="store_true", help="training only (its compiles take minutes each)")
    parser.add_argument("--bf16", action="store_true",
                        help=f"also time {BF16_PROBE}: the eager rollout under bfloat16 autocast (a probe, not a backend)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    threads = [int(t) for t in args.threads.split(",")]
    ms = [int(m) for m in args.samples.split(",")]
    backends = [b for b in BACKENDS if missing_requirement(b, torch.device("cpu")) is None]
    nets = models(args.checkpoint)
    print(f"vfmpc {vfmpc_version} model speed: torch {torch.__version__}, {os.cpu_count()} cores, backends {', '.join(backends)}; "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}, load average {os.getloadavg()[0]:.2f}; "
          f"times in ms, median [range] over {args.rounds} alternating rounds", flush=True)
    inference, naive, startup = [], {}, {}
    if not args.skip_inference:
        print("inference (predict_flows, H=3):", flush=True)
        inference = bench_inference(nets, backends, threads, ms, args.rounds, args.repeats, args.bf16)
        torch.set_num_threads(threads[-1])
        naive = bench_naive(next(iter(nets.values())), args.rounds, args.repeats)
        print(f"shared context vs naive batch (eager, M=20, {threads[-1]} threads): {fmt_range(naive['shared_ms'])} vs "
              f"{fmt_range(naive['naive_ms'])} ms", flush=True)
        startup = {b: bench_startup(args.checkpoint, b) for b in backends if b != "eager"}
        for b, s in startup.items():
            print(f"start-up from the cache ({b}): load_predictor + prepare = {s:.1f} s", flush=True)
    training = []
    if not args.skip_training:
        print(f"training step ({args.train_threads} threads):", flush=True)
        chosen = {name: net for name, net in nets.items() if name[0] in args.train_widths.split(",")}
        training = bench_training(chosen, [int(b) for b in args.train_batches.split(",")], args.seq_len,
                                  args.train_threads, args.rounds, max(1, args.repeats - 1))

    floor = {}
    if inference:
        peak = sgemm_gflops()
        print(f"floor (1 thread): SGEMM 1024² {peak:.0f} GFLOP/s", flush=True)
        for width, net in nets.items():
            total, conv = rollout_flops(net, 20)
            eager_cpu = statistics.median(next(r["cpu_ms"] for r in inference if r["threads"] == 1 and r["width"] == width
                                               and r["M"] == 20 and r["backend"] == "eager")) if 1 in threads else None
            floor[width] = {"gflop": total, "conv_gflop": conv, "sgemm_gflops": peak, "conv_floor_ms": 1e3 * conv / peak}
            need = f"; 2× eager needs ≤ {eager_cpu / 2:.0f} ms" if eager_cpu else ""
            print(f"  width={width} M=20: {total:.2f} GFLOP a rollout, {conv:.2f} of it convolution: ≥ "
                  f"{1e3 * conv / peak:.0f} ms of CPU at the SGEMM rate{need}", flush=True)

    print(f"\ntargets (load average now {os.getloadavg()[0]:.2f}):")
    if inference:
        shipped, half = list(nets)
        best = {}
        for r in inference:
            if r["M"] != 20:
                continue
            if r["threads"] == max(threads) and r["backend"] != BF16_PROBE:  # the targets are of exact backends
                best[(r["width"], r["backend"])] = statistics.median(r["ms"])
            if r["width"] == shipped and r["backend"] != "eager":
                cpu = f", CPU time {fmt_range(r['cpu_speedup_vs_eager'], 2)}×" if r["threads"] == 1 else ""
                print(f"  shipped replan M=20 {r['backend']}, {r['threads']} thread(s): wall "
                      f"{fmt_range(r['speedup_vs_eager'], 2)}×{cpu} eager (target ≥ 2)")
        fastest_half = min(v for (w, _), v in best.items() if w == half)
        print(f"  ½ width fastest {fastest_half:.0f} ms vs ¼ width eager {best[(shipped, 'eager')]:.0f} ms (target ≤)")
    for r in training:
        print(f"  training width={r['width']} batch={r['batch']}: {fmt_range(r['speedup'], 2)}× eager (target ≥ 1.4)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"torch": torch.__version__, "cores": os.cpu_count(), "inference": inference, "naive": naive,
                       "startup_s": startup, "training": training, "floor": floor}, f, indent=2)


if __name__ == "__main__":
    main()
