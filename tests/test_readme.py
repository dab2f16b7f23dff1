"""What the README promises: its Python example runs as written (part of the API contract), and
the extension is one build for every CPython from 3.11 on."""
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
