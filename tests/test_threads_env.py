"""``import vfmpc`` makes torch's OpenMP threads sleep when idle (OMP_WAIT_POLICY=PASSIVE)
unless the user chose a policy, and does so before torch loads."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

PROBE = "import sys, os, vfmpc; print(os.environ.get('OMP_WAIT_POLICY'), 'torch' in sys.modules)"


@pytest.mark.parametrize("given,expected", [(None, "PASSIVE"), ("ACTIVE", "ACTIVE")])
def test_import_sets_a_passive_wait_policy_before_torch_unless_one_is_set(given, expected):
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if given is not None:
        env["OMP_WAIT_POLICY"] = given
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == [expected, "False"]
