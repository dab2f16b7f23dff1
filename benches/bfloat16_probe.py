"""What bfloat16 would buy the planner's forward pass on this CPU (AMX-BF16 / AVX512-BF16), and
how far it moves the outputs. Not a backend: every backend keeps 1e-4 of float32 eager, and
none of these does.

Candidates, timed in alternating rounds at one thread (CPU time, ``time.process_time``), each
against float32 eager (the eager backend's rollout) within its round:

* ``autocast``: the eager rollout under ``torch.autocast("cpu", dtype=torch.bfloat16)``;
* ``mixed``: a copy of the network whose convolutions and linear layers run in bfloat16
  (weights stored in bfloat16, input cast down, output cast back up), everything else
  (LSTM gates, group norms, softmaxes, the flow operator) in float32;
* ``mixed-compiled``: ``mixed`` through ``torch.compile`` (static M, compiled in this process);
* ``--aoti``: ``mixed`` exported with M dynamic and compiled by AOTInductor (freezing off: with
  it on, torch 2.15's binary-folding pass fails on this graph), as the ``compiled`` backend
  builds its package. Minutes to build, into a temporary folder.

Usage: python benches/bfloat16_probe.py [--samples 20,40] [--rounds 4] [--aoti]
"""
from __future__ import annotations

import argparse
import copy
import os
import statistics
import tempfile
import time
from typing import Callable

from vfmpc import __version__ as vfmpc_version  # before torch: vfmpc sets OMP_WAIT_POLICY
import torch
from torch import Tensor, nn

from vfmpc.model.backends import MAX_SAMPLES, verification_inputs
from vfmpc.model.cdna import CDNA, apply_cdna_shifted
from vfmpc.model.checkpoint import load_model
from vfmpc.model.rollout import FlowRollout, output_names

HORIZON = 3


class BFloat16Layer(nn.Module):
    """`layer` computed in bfloat16 between float32 neighbours."""

    def __init__(self, layer: nn.Module) -> None:
        super().__init__()
        self.layer = layer.to(torch.bfloat16)

    def forward(self, x: Tensor) -> Tensor:
        return self.layer(x.to(torch.bfloat16)).float()


def with_bfloat16_layers(model: CDNA) -> CDNA:
    """A copy of `model` whose convolutions and linear layers run in bfloat16."""
    mixed = copy.deepcopy(model)
    for parent in list(mixed.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
                setattr(parent, name, BFloat16Layer(child))
    return mixed.eval()


def aoti_runner(module: nn.Module, inputs: tuple[Tensor, ...], folder: str) -> Callable[..., tuple[Tensor, ...]]:
    samples = torch.export.Dim("M", min=1, max=MAX_SAMPLES)
    path = os.path.join(folder, "mixed.pt2")
    with torch.no_grad():
        program = torch.export.export(module, inputs, dynamic_shapes=({}, {}, {0: samples}), strict=False)
        torch._inductor.aoti_compile_and_package(program, package_path=path, inductor_configs={"freezing": False})
    loader = torch._C._aoti.AOTIModelPackageLoader(path, "model", False, 1, -1)
    return lambda *x: tuple(loader.run(list(x)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", default="default")
    parser.add_argument("--samples", default="20,40")
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--aoti", action="store_true", help="also build and time the AOTInductor package of `mixed`")
    args = parser.parse_args()
    torch.set_num_threads(1)
    model, _ = load_model(args.checkpoint, device="cpu")
    model.eval()
    eager = FlowRollout(model, apply_cdna_shifted).eval()
    mixed = FlowRollout(with_bfloat16_layers(model), apply_cdna_shifted).eval()
    compiled = torch.compile(mixed, dynamic=False)

    def autocast(*x: Tensor) -> tuple[Tensor, ...]:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return eager(*x)

    candidates: dict[str, Callable[..., tuple[Tensor, ...]]] = {
        "eager": eager, "autocast": autocast, "mixed": mixed, "mixed-compiled": compiled}
    folder = tempfile.TemporaryDirectory(prefix="vfmpc-bf16-")
    if args.aoti:
        start = time.perf_counter()
        candidates["mixed-aoti"] = aoti_runner(mixed, verification_inputs(model, HORIZON, 40, torch.device("cpu")),
                                               folder.name)
        print(f"mixed-aoti built in {time.perf_counter() - start:.0f} s", flush=True)
    print(f"vfmpc {vfmpc_version} bfloat16 probe: torch {torch.__version__}, 1 thread, load average "
          f"{os.getloadavg()[0]:.2f}; CPU ms, median [range] over {args.rounds} alternating rounds", flush=True)
    names = output_names(model)
    with torch.inference_mode():
        for m in (int(s) for s in args.samples.split(",")):
            inputs = tuple(t.contiguous() for t in verification_inputs(model, HORIZON, m, torch.device("cpu")))
            reference = eager(*inputs)
            for name, run in candidates.items():
                start = time.process_time()
                got = run(*inputs)
                first = time.process_time() - start
                errors = ", ".join(f"{n} {float((a.float() - b).abs().max()):.2g}" for n, a, b in zip(names, got, reference))
                print(f"  M={m} {name}: first call {first:.1f} s CPU; largest difference from eager: {errors}", flush=True)
            times: dict[str, list[float]] = {name: [] for name in candidates}
            ratios: dict[str, list[float]] = {name: [] for name in candidates}
            for _ in range(args.rounds):
                now = {}
                for name, run in candidates.items():
                    start = time.process_time()
                    run(*inputs)
                    now[name] = time.process_time() - start
                for name in candidates:
                    times[name].append(1e3 * now[name])
                    ratios[name].append(now["eager"] / now[name])
            for name in candidates:
                t, r = times[name], ratios[name]
                print(f"  M={m} {name:>14}: {statistics.median(t):6.1f} [{min(t):.1f}–{max(t):.1f}] ms, "
                      f"{statistics.median(r):.2f}× [{min(r):.2f}–{max(r):.2f}] eager", flush=True)
    folder.cleanup()


if __name__ == "__main__":
    main()
