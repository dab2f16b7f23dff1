"""The ``vfmpc`` command line. Each subcommand lives in the module that owns the job and
exposes ``add_arguments(parser)`` and ``run(args) -> int``; modules are imported only when
their subcommand runs, so ``vfmpc --help`` does not pay for torch or mujoco."""
from __future__ import annotations

import argparse
import importlib
import sys

# subcommand -> (module, one-line help)
SUBCOMMANDS = {
    "collect": ("vfmpc.data.collect", "collect random-push episodes into HDF5 shards"),
    "train": ("vfmpc.model.train", "train the CDNA video prediction model"),
    "model-eval": ("vfmpc.eval.model_eval", "PSNR/SSIM of model predictions vs copy-last-frame; --tasks: designated-pixel motion"),
    "eval": ("vfmpc.eval.harness", "closed-loop evaluation of visual MPC and baselines"),
    "demo": ("vfmpc.demo", "the default evaluation suite with the shipped checkpoint"),
    "serve": ("vfmpc.serve.cli", "a local web page: click a pixel and its goal, watch the robot plan and push"),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="vfmpc", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in SUBCOMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0
    name = argv[0]
    if name not in SUBCOMMANDS:
        parser.error(f"unknown command {name!r}; choose from {', '.join(SUBCOMMANDS)}")
    module = importlib.import_module(SUBCOMMANDS[name][0])
    cmd_parser = argparse.ArgumentParser(prog=f"vfmpc {name}", description=SUBCOMMANDS[name][1])
    module.add_arguments(cmd_parser)
    args = cmd_parser.parse_args(argv[1:])
    return int(module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
