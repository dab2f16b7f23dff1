"""The ``vfmpc`` command line. Each subcommand lives in the module that owns the job and
exposes ``add_arguments(parser)`` and ``run(args) -> int``; modules are imported only when
their subcommand runs, so ``vfmpc --help`` does not pay for torch or mujoco.

A user's mistake (a ``vfmpc.errors.UserError`` from ``run``, or a bad argument) is one line on
stderr, ``vfmpc <command>: error: <message>``, with exit status 2; any other exception is a
fault of vfmpc and keeps its traceback."""
from __future__ import annotations

import argparse
import importlib
import sys

DESCRIPTION = """\
Visual model-predictive control for robot pushing, after Finn & Levine, "Deep
Visual Foresight for Planning Robot Motion" (ICRA 2017): a simulated arm pushes
objects until chosen pixels of its camera image reach their goal pixels,
planning with a learned video prediction model (CDNA) and the cross-entropy
method."""
EPILOG = """typical use:
  vfmpc demo                          the default suite with the shipped model (make demo)
  vfmpc collect --out data            random pushes to train on
  vfmpc train --data data --out run --steps 5000
  vfmpc model-eval --data data --checkpoint run/model.pt --json scores.json
  vfmpc eval --checkpoint run/model.pt --json results.json --gif gifs
  vfmpc serve --open                  click a pixel and its goal in the browser

'vfmpc COMMAND --help' lists a command's options with their defaults."""

# subcommand -> (module, one-line help)
SUBCOMMANDS = {
    "collect": ("vfmpc.data.collect", "collect random-push episodes into HDF5 shards"),
    "train": ("vfmpc.model.train", "train the CDNA video prediction model"),
    "model-eval": ("vfmpc.eval.model_eval", "PSNR/SSIM of model predictions vs copy-last-frame; --tasks: designated-pixel motion"),
    "eval": ("vfmpc.eval.harness", "closed-loop evaluation of visual MPC and baselines"),
    "track-eval": ("vfmpc.eval.track_eval", "tracking benchmark: pixel trackers against ground truth along pushes"),
    "demo": ("vfmpc.demo", "the default evaluation suite with the shipped checkpoint"),
    "serve": ("vfmpc.serve.cli", "a local web page: click a pixel and its goal, watch the robot plan and push"),
}


class ArgumentParser(argparse.ArgumentParser):
    """argparse with its errors on one line, like the CLI's other user errors."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Every option's help ends with its default, unless the default is None or False (a
    switch that is off, an option that is unset) or the help already shows it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (not action.option_strings or "%(default)" in text
                or action.default is None or action.default is False or action.default is argparse.SUPPRESS):
            return text
        return f"{text} (default: %(default)s)" if text else "(default: %(default)s)"


def command_parser(name: str) -> ArgumentParser:
    """The parser of ``vfmpc <name>``, with the subcommand's arguments."""
    module = importlib.import_module(SUBCOMMANDS[name][0])
    parser = ArgumentParser(prog=f"vfmpc {name}", description=SUBCOMMANDS[name][1], formatter_class=HelpFormatter)
    module.add_arguments(parser)
    return parser


def _version() -> str:
    from vfmpc import __version__

    return f"vfmpc {__version__}"


def main(argv: list[str] | None = None) -> int:
    from vfmpc.errors import UserError, one_line

    argv = sys.argv[1:] if argv is None else argv
    parser = ArgumentParser(prog="vfmpc", description=DESCRIPTION, epilog=EPILOG, formatter_class=HelpFormatter)
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in SUBCOMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0
    if argv[0] == "--version":
        print(_version())
        return 0
    name = argv[0]
    if name not in SUBCOMMANDS:
        parser.error(f"unknown command {name!r}; choose from {', '.join(SUBCOMMANDS)}")
    module = importlib.import_module(SUBCOMMANDS[name][0])
    args = command_parser(name).parse_args(argv[1:])
    try:
        return int(module.run(args) or 0)
    except UserError as exc:
        print(f"vfmpc {name}: error: {one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vfmpc {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
