"""The command line's conventions: a user's mistake is one line ``vfmpc <command>: error: ...``
on stderr with exit status 2 and no traceback (one table of every such mistake); an internal
error keeps its traceback; ``--version``, the description, defaults in every ``--help``,
``--quiet`` everywhere."""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from vfmpc.cli import DESCRIPTION, SUBCOMMANDS, command_parser, main
from vfmpc.eval.tasks import TASKS_DIR

from model_synthetic import write_shards


class Unpicklable:
    """A class of this test module: a weights-only load must refuse to unpickle it."""


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, str]:
    root = tmp_path_factory.mktemp("user_errors")
    rng = np.random.default_rng(0)
    (root / "random.pt").write_bytes(rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
    torch.save({"format": "vfmpc-cdna", "extra": Unpicklable()}, root / "unsafe.pt")
    (root / "nested.json").write_text("[" * 100_000 + "]" * 100_000)
    suite = json.loads((TASKS_DIR / "default.json").read_text())
    (root / "huge.json").write_text(json.dumps({**suite, "image_size": 4096}))
    (root / "latin1.json").write_bytes(json.dumps({**suite, "description": "d\u00e9faut"}, ensure_ascii=False).encode("latin-1"))
    # 6-frame episodes at 16x16 (5 steps): shorter than the default --horizons 3,8 need
    short = write_shards(root / "short", episodes=4, steps=5, size=16, per_shard=2)
    truncated = root / "truncated"
    truncated.mkdir()
    whole = (short / "shard-00000.h5").read_bytes()
    (truncated / "shard-00000.h5").write_bytes(whole[: len(whole) // 2])
    (root / "empty").mkdir()
    return {"root": str(root), "short": str(short), "truncated": str(truncated),
            **{name: str(root / name) for name in ("random.pt", "unsafe.pt", "nested.json", "huge.json",
                                                   "latin1.json", "empty")}}


# Should a case not fail, it runs one cheap episode, not a suite.
CHEAP = ["--methods", "initial", "--limit", "1", "--steps", "1", "--quiet"]
MODEL = ["--methods", "visual_mpc", "--limit", "1", "--steps", "1", "--quiet"]
# (argv with {placeholders} from `files`, what the one line must say); the command is argv[0].
USER_ERRORS = [
    (["train", "--data", "{root}/missing", "--out", "{root}/run", "--steps", "1"], "--data: {root}/missing is not a folder"),
    (["train", "--data", "{empty}", "--out", "{root}/run", "--steps", "1"], "--data: no shard-*.h5 files in {empty}"),
    (["model-eval", "--data", "{root}/missing", "--json", "{root}/x.json"], "--data: {root}/missing is not a folder"),
    (["eval", "--checkpoint", "{root}/nope.pt", *MODEL], "checkpoint not found: {root}/nope.pt"),
    (["demo", "--checkpoint", "{root}/nope.pt", "--out", "{root}/demo", "--no-gif", "--methods", "visual_mpc",
      "--limit", "1"], "checkpoint not found"),
    (["model-eval", "--checkpoint", "{root}/nope.pt", "--data", "{short}", "--horizons", "1,2", "--json", "{root}/x.json"],
     "checkpoint not found"),
    (["train", "--init", "{root}/nope.pt", "--data", "{short}", "--out", "{root}/run", "--steps", "1", "--seq-len", "4",
      "--quiet"], "checkpoint not found"),
    (["eval", "--checkpoint", "{random.pt}", *MODEL], "{random.pt}: not a readable checkpoint"),
    (["eval", "--checkpoint", "{unsafe.pt}", *MODEL], "holds Python objects"),
    (["eval", "--repeats", "0", *CHEAP], "repeats: expected >= 1, got 0"),
    (["train", "--resume", "--data", "{short}", "--out", "{root}/fresh", "--steps", "1"], "--resume: no checkpoint at"),
    (["model-eval", "--data", "{short}", "--json", "{root}/x.json"], "--horizons 3,8: horizon 8 needs 10 frames"),
    (["model-eval", "--data", "{short}", "--horizons", "1,2", "--json", "{root}/x.json"],
     "the model predicts 64x64 frames, the episodes in {short} are 16x16"),
    (["model-eval", "--data", "{truncated}", "--horizons", "1", "--json", "{root}/x.json"], "corrupt or truncated shard"),
    (["train", "--data", "{truncated}", "--out", "{root}/run", "--steps", "1", "--seq-len", "3"], "corrupt or truncated shard"),
    (["train", "--data", "{short}", "--out", "{root}/run", "--steps", "1"], "--seq-len: 10 frames per sequence"),
    (["train", "--data", "{short}", "--out", "{root}/run", "--steps", "0", "--seq-len", "4"], "steps must be a positive"),
    (["train", "--data", "{short}", "--out", "{root}/run", "--steps", "1", "--device", "abacus"], "not a torch device"),
    (["eval", "--tasks", "{nested.json}", *CHEAP], "{nested.json}: nested too deeply"),
    (["eval", "--tasks", "{huge.json}", *CHEAP], "image_size: expected an integer <= 1024, got 4096"),
    (["eval", "--tasks", "{latin1.json}", *CHEAP], "{latin1.json}: not UTF-8 text"),
    (["eval", "--tasks", "{root}/nowhere.json", *CHEAP], "neither a built-in suite"),
    (["collect", "--episodes", "-1", "--out", "{root}/c"], "episodes: expected an integer >= 1, got -1"),
    (["collect", "--image-size", "4", "--out", "{root}/c", "--preview"], "image_size: expected an integer in [8, 1024]"),
    (["collect", "--episodes", "x", "--out", "{root}/c"], "argument --episodes: invalid int value: 'x'"),
    (["eval", "--no-such-flag"], "unrecognized arguments: --no-such-flag"),
    (["frobnicate"], "unknown command 'frobnicate'"),
]


def fill(text: str, files: dict[str, str]) -> str:
    for key, value in files.items():
        text = text.replace("{" + key + "}", value)
    return text


def run_cli(argv: list[str], capsys) -> tuple[int, str]:
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's errors exit
        rc = exc.code
    return rc, capsys.readouterr().err


@pytest.mark.parametrize("argv, message", USER_ERRORS, ids=[" ".join(a[:3]) + f" #{i}" for i, (a, _) in enumerate(USER_ERRORS)])
def test_a_user_error_is_one_line_and_exit_2(argv, message, files, capsys, monkeypatch):
    monkeypatch.setenv("VFMPC_THREADS", "1")
    argv, message = [fill(a, files) for a in argv], fill(message, files)
    rc, err = run_cli(argv, capsys)
    command = argv[0] if argv[0] in SUBCOMMANDS else None
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2, err
    assert len(lines) == 1, err
    assert lines[0].startswith(f"vfmpc {command}: error: " if command else "vfmpc: error: "), lines[0]
    assert message in lines[0], lines[0]
    assert "Traceback" not in err and "weights_only" not in err


def test_vfmpc_threads_must_be_a_number(files, capsys, monkeypatch):
    monkeypatch.setenv("VFMPC_THREADS", "many")
    rc, err = run_cli(["train", "--data", files["short"], "--out", files["root"] + "/run", "--steps", "1"], capsys)
    assert rc == 2 and err.strip() == "vfmpc train: error: VFMPC_THREADS must be a positive integer, got 'many'"


def test_in_a_real_process_a_user_error_has_no_traceback_and_an_internal_one_does(tmp_path):
    env = {**os.environ, "VFMPC_THREADS": "1"}
    user = subprocess.run([sys.executable, "-m", "vfmpc.cli", "eval", "--repeats", "0"], capture_output=True,
                          text=True, env=env, timeout=120)
    assert user.returncode == 2 and user.stderr == "vfmpc eval: error: repeats: expected >= 1, got 0\n"
    # A ValueError that is not the user's (here: raised by a command's code itself) is a bug.
    internal = subprocess.run(
        [sys.executable, "-c", "import sys, vfmpc.cli, vfmpc.demo as demo\n"
         "def broken(args): raise ValueError('operands could not be broadcast')\n"
         "demo.run = broken\nsys.exit(vfmpc.cli.main(['demo']))"],
        capture_output=True, text=True, env=env, timeout=120)
    assert internal.returncode == 1
    assert "Traceback (most recent call last)" in internal.stderr
    assert internal.stderr.rstrip().endswith("ValueError: operands could not be broadcast")


def test_version_and_the_whole_description(capsys):
    import vfmpc

    assert main(["--version"]) == 0
    assert capsys.readouterr().out == f"vfmpc {vfmpc.__version__}\n"
    assert main(["--help"]) == 0
    text = capsys.readouterr().out
    assert DESCRIPTION in text and DESCRIPTION.rstrip().endswith("method.")
    assert all(name in text for name in SUBCOMMANDS)


def _options(name: str) -> list[argparse.Action]:
    return [a for a in command_parser(name)._actions if a.option_strings and a.dest != "help"]


@pytest.mark.parametrize("name", list(SUBCOMMANDS))
def test_every_help_shows_the_defaults(name):
    parser = command_parser(name)
    formatter = parser._get_formatter()
    for action in _options(name):
        if action.default in (None, False):
            continue
        shown = formatter._expand_help(action) if action.help else ""
        assert f"default: {action.default}" in shown, f"vfmpc {name} {action.option_strings[0]}: {shown!r}"
    assert "(default:" in parser.format_help()


@pytest.mark.parametrize("name", list(SUBCOMMANDS))
def test_every_command_takes_quiet_and_no_progress(name):
    by_flag = {flag: a for a in _options(name) for flag in a.option_strings}
    assert by_flag["--quiet"] is by_flag["--no-progress"], name


def test_demo_limit_runs_only_the_first_tasks(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("VFMPC_THREADS", "1")
    assert main(["demo", "--limit", "1", "--methods", "initial", "--no-gif", "--quiet", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "demo.json").read_text())
    assert [r["task"] for r in summary["methods"]["initial"]["per_task"]] == ["push00"]
    assert "1 tasks of suite 'default'" in capsys.readouterr().out
    rc, err = run_cli(["demo", "--limit", "0", "--out", str(tmp_path)], capsys)
    assert rc == 2 and "limit: expected >= 1" in err


def _raise_two_line_error(*args, **kwargs):
    raise ValueError("first line of the message\n  second line of it")


@pytest.mark.parametrize("argv, module, name", [
    (["eval", "--tasks", "default", "--methods", "visual_mpc", "--backend", "eager"], "vfmpc.eval.harness", "check_model_arguments"),
    (["demo", "--methods", "visual_mpc", "--backend", "eager"], "vfmpc.eval.harness", "check_model_arguments"),
    (["model-eval", "--tasks", "default", "--backend", "eager", "--json", "m.json"], "vfmpc.eval.model_eval", "check_model_arguments"),
    (["serve", "--backend", "eager", "--port", "0"], "vfmpc.serve.cli", "check_model_arguments"),
], ids=["eval", "demo", "model-eval", "serve"])
def test_a_several_line_user_error_is_printed_on_one_line(argv, module, name, capsys, monkeypatch, tmp_path):
    import importlib

    monkeypatch.setenv("VFMPC_THREADS", "1")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(importlib.import_module(module), name, _raise_two_line_error)
    rc, err = run_cli(argv, capsys)
    assert rc == 2, err
    assert err == f"vfmpc {argv[0]}: error: first line of the message second line of it\n"
