"""Start-up of a second ``vfmpc demo``: seconds from launching the process to its first
``predict_flows`` call (the first plan), per backend, with warm caches.

Each run is a fresh interpreter (imports, checkpoint, backend artefact from ``$VFMPC_CACHE``,
environment, first render, controller); the backends are run in alternation so that other jobs
on the machine weigh on each alike. A backend whose artefact is not yet built is built by a
warm-up run first, which is not timed.

Usage: python benches/demo_start.py [--backends auto,eager] [--runs 3]
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

# Runs in the child: stop at the first plan and print the time since the parent launched it.
CHILD = """
import os, sys, time
t0 = float(os.environ["DEMO_START_T0"])
import vfmpc.model.predictor as predictor
def first_plan(self, *args, **kwargs):
    print(f"{time.time() - t0:.3f}", flush=True)
    os._exit(0)
predictor.VideoPredictor.predict_flows = first_plan
from vfmpc.cli import main
sys.exit(main(["demo", "--methods", "visual_mpc", "--backend", sys.argv[1], "--out", sys.argv[2], "--quiet"]))
"""


def time_start(backend: str, out: str) -> float:
    env = {**os.environ, "DEMO_START_T0": repr(time.time())}
    done = subprocess.run([sys.executable, "-c", CHILD, backend, out], env=env, capture_output=True, text=True,
                          timeout=1800)
    lines = done.stdout.strip().splitlines()
    if done.returncode != 0 or not lines:
        raise RuntimeError(f"vfmpc demo --backend {backend} did not reach its first plan:\n{done.stderr[-2000:]}")
    return float(lines[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backends", default="auto,eager", help="comma-separated backends")
    parser.add_argument("--runs", type=int, default=3, help="timed runs per backend")
    args = parser.parse_args()
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    os.environ.setdefault("VFMPC_THREADS", "1")
    times: dict[str, list[float]] = {b: [] for b in backends}
    with tempfile.TemporaryDirectory() as out:
        for backend in backends:  # warm-up: builds a missing artefact, fills the page cache
            time_start(backend, out)
        for _ in range(args.runs):
            for backend in backends:
                times[backend].append(time_start(backend, out))
    load = os.getloadavg()[0]
    print(f"second `vfmpc demo --methods visual_mpc` to its first plan, s ({args.runs} runs, load average {load:.1f})")
    for backend, ts in times.items():
        print(f"  {backend:8s} median {statistics.median(ts):.2f}  range {min(ts):.2f}-{max(ts):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
