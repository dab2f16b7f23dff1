"""A training run's files after a kill (issue 16, defect 11): model.pt and checkpoint.pt are
always of the same step, and the next start removes every temporary file and half-written
step. Crashes are simulated at each file-system operation of a save, and real SIGKILLs hit
a training process while it checkpoints every step."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from vfmpc.files import TEMP_MARK
from vfmpc.model import CDNA, CDNAConfig
from vfmpc.model import checkpoint as ckpt
from vfmpc.model.checkpoint import STATE_DIR, prepare_run_dir, save_run_state, weights_payload
from vfmpc.model.train import CHECKPOINT_NAME, WEIGHTS_NAME

from model_synthetic import write_shards

CONFIG = CDNAConfig(image_size=16, width=0.25)
NAMES = (CHECKPOINT_NAME, WEIGHTS_NAME)


def payloads(step: int) -> dict[str, dict]:
    torch.manual_seed(step)
    state = CDNA(CONFIG).state_dict()
    weights = weights_payload(CONFIG, state)
    return {CHECKPOINT_NAME: {**weights, "step": step}, WEIGHTS_NAME: weights}


def step_of_both(run: Path) -> int | None:
    """The step both files hold (None: neither exists yet); fails if they disagree."""
    present = [(run / n).exists() for n in NAMES]
    if not any(present):
        return None
    assert all(present), f"only one of {NAMES} exists: {present}"
    training = torch.load(run / CHECKPOINT_NAME, weights_only=True)
    model = torch.load(run / WEIGHTS_NAME, weights_only=True)["model"]
    assert training["model"].keys() == model.keys()
    for key in model:
        assert torch.equal(training["model"][key], model[key]), f"{key}: model.pt is not checkpoint.pt's step"
    return training["step"]


def leftovers(run: Path) -> list[str]:
    found = [p.name for p in run.rglob("*") if TEMP_MARK in p.name]
    state = run / STATE_DIR
    steps = [p.name for p in state.glob("step-*")] if state.is_dir() else []
    return found + (steps if len(steps) > 1 else [])


class Crash(Exception):
    pass


@pytest.mark.parametrize("legacy", [False, True], ids=["run-folder", "older-vfmpc-files"])
def test_a_crash_at_any_point_of_a_save_leaves_both_files_on_one_step(tmp_path, monkeypatch, legacy):
    # Count the file-system operations of one save, then crash at each in turn.
    operations = ("replace", "symlink", "rmtree", "save")
    calls: list[str] = []
    real = {"replace": os.replace, "symlink": os.symlink, "rmtree": ckpt.shutil.rmtree, "save": torch.save}

    def counting(name, limit):
        def op(*args, **kwargs):
            calls.append(name)
            if limit is not None and len(calls) > limit:
                raise Crash(name)
            return real[name](*args, **kwargs)
        return op

    def patch(limit):
        calls.clear()
        monkeypatch.setattr(ckpt.os, "replace", counting("replace", limit))
        monkeypatch.setattr(ckpt.os, "symlink", counting("symlink", limit))
        monkeypatch.setattr(ckpt.shutil, "rmtree", counting("rmtree", limit))
        monkeypatch.setattr(ckpt.torch, "save", counting("save", limit))

    def fresh(run: Path) -> None:
        if legacy:  # the two files as an older vfmpc wrote them, at step 1
            run.mkdir()
            for name, payload in payloads(1).items():
                ckpt.atomic_torch_save(payload, run / name)
        else:
            save_run_state(run, 1, payloads(1))

    patch(None)
    fresh(tmp_path / "count")
    calls.clear()
    save_run_state(tmp_path / "count", 2, payloads(2))
    n_ops = len(calls)
    assert n_ops >= 4 and set(calls) <= set(operations)
    for crash_at in range(n_ops):
        run = tmp_path / f"crash{crash_at}"
        patch(None)
        fresh(run)
        patch(crash_at)
        with pytest.raises(Crash):
            save_run_state(run, 2, payloads(2))
        patch(None)
        if legacy:
            # Converting an older run folder (regular files to links) is the one window in
            # which the two names can be of different steps; both stay readable.
            for name in NAMES:
                torch.load(run / name, weights_only=True)
        else:
            step = step_of_both(run)
            assert step in (1, 2), f"crash at operation {crash_at} ({calls[-1]}): files on step {step}"
        prepare_run_dir(run, NAMES)  # the next start
        assert leftovers(run) == [], f"crash at operation {crash_at}"
        save_run_state(run, 3, payloads(3))
        assert step_of_both(run) == 3 and leftovers(run) == []


def test_the_stable_names_are_links_into_one_step_folder(tmp_path):
    save_run_state(tmp_path, 4, payloads(4))
    save_run_state(tmp_path, 4, payloads(4))  # the same step twice (a run already at its end)
    save_run_state(tmp_path, 8, payloads(8))
    assert step_of_both(tmp_path) == 8 and leftovers(tmp_path) == []
    for name in NAMES:
        assert os.readlink(tmp_path / name) == f"{STATE_DIR}/latest/{name}"
    assert len(list((tmp_path / STATE_DIR).glob("step-*"))) == 1


def test_killed_writes_of_any_file_are_removed_at_the_next_start(tmp_path):
    save_run_state(tmp_path, 1, payloads(1))
    stale = [tmp_path / f"checkpoint.pt{TEMP_MARK}999999.pt", tmp_path / f"log.csv{TEMP_MARK}999999.csv",
             tmp_path / STATE_DIR / f"latest{TEMP_MARK}999999"]
    for p in stale:
        p.write_bytes(b"half")
    half_step = tmp_path / STATE_DIR / "step-00000002-deadbeef"
    half_step.mkdir()
    (half_step / CHECKPOINT_NAME).write_bytes(b"half")
    removed = prepare_run_dir(tmp_path, NAMES)
    assert set(stale) | {half_step} <= set(removed)
    assert leftovers(tmp_path) == [] and step_of_both(tmp_path) == 1


@pytest.mark.slow
def test_sigkill_during_checkpointing_never_splits_the_files(tmp_path):
    data = write_shards(tmp_path / "data", episodes=8, steps=5, size=16, seed=0, per_shard=4)
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "vfmpc.cli", "train", "--data", str(data), "--out", str(run), "--steps", "400",
           "--batch", "2", "--seq-len", "3", "--width", "0.25", "--checkpoint-every", "1", "--val-fraction", "0",
           "--no-progress"]
    env = {**os.environ, "VFMPC_THREADS": "1", "OMP_NUM_THREADS": "1"}
    steps_seen = []
    for attempt, delay in enumerate((6.0, 1.3, 2.9)):
        proc = subprocess.Popen(cmd + (["--resume"] if attempt else []), env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        # Wait for the run to be checkpointing (a step folder exists), then kill it mid-loop.
        deadline = time.monotonic() + 120
        while not list((run / STATE_DIR).glob("step-*")) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read().decode()
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        step = step_of_both(run)  # checked before any restart cleans up
        assert step is not None and step >= 1
        steps_seen.append(step)
    prepare_run_dir(run, NAMES)
    assert leftovers(run) == []
    assert steps_seen == sorted(steps_seen)
