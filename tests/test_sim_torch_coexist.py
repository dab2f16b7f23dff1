"""Rendering and torch training in one process: Mesa's EGL loads its own LLVM, and triton's
LLVM-based extension imported after it used to segfault (render, then torch.optim.Adam)."""
import subprocess
import sys

SCRIPT = """
import torch
from vfmpc.sim import PushEnv
env = PushEnv(image_size=16)
obs, _ = env.reset(seed=0)
assert obs["image"].shape == (16, 16, 3)
torch.optim.Adam(torch.nn.Linear(2, 2).parameters(), lr=1e-3)  # imports torch._dynamo
print("ok")
"""


def test_render_then_build_an_optimizer_in_one_process():
    result = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().endswith("ok")
