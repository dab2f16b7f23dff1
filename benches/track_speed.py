"""Time per update of the pixel trackers on one core: ``FlowTracker`` (the default) against
the previous ``FlowTrackerV1``, on the same recorded pushes, alternating the two.

    VFMPC_THREADS=1 .venv/bin/python benches/track_speed.py [--tasks track_tune] [--limit 6]
        [--rounds 3] [--size 256]

Each round replays every recording to each tracker in turn; the figures are the thread's CPU
time per update (what one core spends; other jobs on the machine do not add to it) and the
wall time, median and 95th percentile over all updates, and the CPU-time ratio. The budget
is 30 ms per update at the default render size, beside the model's forward pass.
"""
from __future__ import annotations

import argparse
import os

os.environ.setdefault("VFMPC_THREADS", "1")

import numpy as np  # noqa: E402

from vfmpc.eval.tasks import TaskSuite, load_tasks  # noqa: E402
from vfmpc.eval.track_eval import parse_trackers, push_seed, record_push, replay  # noqa: E402
from vfmpc.sim import PushEnv  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", default="track_tune")
    parser.add_argument("--limit", type=int, default=6)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--size", type=int, default=256)
    args = parser.parse_args()
    full = load_tasks(args.tasks)
    suite = TaskSuite(full.name, full.image_size, full.tasks[: args.limit], full.description)
    specs = parse_trackers(f"flow[size={args.size}],flow_v1[size={args.size}]")
    env = PushEnv(image_size=suite.image_size)
    try:
        recordings = [record_push(env, suite, t, "oracle_mpc", 0, [args.size], push_seed(0, i, 0, "oracle_mpc"))
                      for i, t in enumerate(suite.tasks)]
    finally:
        env.close()
    cpu: dict[str, list[float]] = {s.label: [] for s in specs}
    wall: dict[str, list[float]] = {s.label: [] for s in specs}
    for _ in range(args.rounds):
        for recording in recordings:
            for spec in specs:  # alternate: load on the machine hits both alike
                record = replay(spec.build(suite.image_size), recording)
                cpu[spec.label] += record["update_cpu_ms"]
                wall[spec.label] += record["update_ms"]
    print(f"{len(recordings)} oracle_mpc pushes of {args.tasks} x {args.rounds} rounds, render {args.size}x{args.size}, "
          f"VFMPC_THREADS={os.environ['VFMPC_THREADS']}")
    for label in cpu:
        c, w = np.asarray(cpu[label]), np.asarray(wall[label])
        print(f"{label:22s} cpu {np.median(c):6.2f} ms (p95 {np.percentile(c, 95):6.2f})   "
              f"wall {np.median(w):6.2f} ms (p95 {np.percentile(w, 95):6.2f})   n={c.size}")
    new, old = (np.median(cpu[s.label]) for s in specs)
    print(f"cpu time per update, flow / flow_v1: {new / old:.2f}")


if __name__ == "__main__":
    main()
