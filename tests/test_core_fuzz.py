"""Runs the property-based fuzz of the Rust entry points (tests/fuzz_core.py) in a child
process: an abort or segfault there fails this test instead of killing the test session."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

FUZZ = Path(__file__).with_name("fuzz_core.py")


def test_fuzz_of_every_entry_point_in_a_child_process():
    env = {**os.environ, "VFMPC_THREADS": "2"}  # the parallel paths too, on any machine
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-W", "ignore::RuntimeWarning",
           "--hypothesis-show-statistics", str(FUZZ)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    report = f"exit status {done.returncode}\n{done.stdout[-6000:]}\n{done.stderr[-3000:]}"
    assert done.returncode == 0, report
    assert "3 passed" in done.stdout, report
