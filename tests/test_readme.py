"""What the README promises: its Python examples run as written (part of the API contract), and
the extension is one build for every CPython from 3.11 on."""
import os
import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_planner_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README has no python example"
    result = subprocess.run([sys.executable, "-c", blocks[0]], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "step 5" in result.stdout


def test_the_extension_is_built_for_the_stable_abi():
    # pyproject.toml builds with pyo3's abi3-py311: one extension for every CPython >= 3.11
    # (checked by hand on 3.12 and 3.13 with the wheel `maturin build` makes).
    import vfmpc._core

    assert vfmpc._core.__file__.endswith(".abi3.so"), vfmpc._core.__file__


def test_readme_own_loop_runs_visual_mpc_on_the_gymnasium_env():
    blocks = [b for b in re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S) if "gym.make" in b]
    assert len(blocks) == 1, "README: one example of visual MPC in your own loop"
    code = blocks[0]
    lines = [line for line in code.splitlines() if line.strip()]
    assert len(lines) <= 12, f"the own-loop example has {len(lines)} lines"
    assert "from_checkpoint(\"default\")" in code and "mpc.act(obs)" in code
    env = {**os.environ, "VFMPC_THREADS": "1"}  # the printed figures are for one thread
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert result.returncode == 0, result.stderr
    start, final = map(float, re.fullmatch(r"([\d.]+) px -> ([\d.]+) px from the goal\n", result.stdout).groups())
    assert final < 0.5 * start  # the shipped model pushes the pixel most of the way
    promised = re.search(r"prints `([\d.]+ px -> [\d.]+ px from the goal)`", README.read_text()).group(1)
    assert result.stdout.strip() == promised


def test_readme_tracker_example_follows_the_pushed_point():
    blocks = [b for b in re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S) if "FlowTracker(" in b]
    assert len(blocks) == 1, "README: one example of the tracker on its own"
    env = {**os.environ, "VFMPC_THREADS": "1"}
    result = subprocess.run([sys.executable, "-c", blocks[0]], capture_output=True, text=True, timeout=300, env=env)
    assert result.returncode == 0, result.stderr
    moved, error = map(float, re.fullmatch(r"moved ([\d.]+) px, tracked within ([\d.]+) px\n", result.stdout).groups())
    assert moved > 3.0 and error < 1.0
    promised = re.search(r"prints `(moved [\d.]+ px, tracked within [\d.]+ px)`", README.read_text()).group(1)
    assert result.stdout.strip() == promised
