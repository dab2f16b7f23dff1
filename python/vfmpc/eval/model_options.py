"""The command-line options of the commands that load the video model for planning
(``vfmpc eval``, ``demo``, ``model-eval``): ``--backend`` and ``--device``. Declared here
without torch, checked when the command runs."""
from __future__ import annotations

import argparse


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    """--backend and --device for the commands that load the video model. Checked when the
    command runs (``check_model_arguments``), so that ``--help`` imports no torch."""
    parser.add_argument("--backend", default="auto",
                        help="inference backend: auto (default: the fastest that runs here), eager, compiled "
                        "(AOTInductor, built once per checkpoint into $VFMPC_CACHE), onnx (ONNX Runtime, vfmpc[onnx])")
    parser.add_argument("--device", default=None, help="cpu, cuda, cuda:1 … (default: CUDA when available)")


def check_model_arguments(args: argparse.Namespace) -> None:
    """ValueError (for the CLI's one-line error) if --backend/--device cannot run here."""
    from vfmpc.model.backends import BackendUnavailable, check_backend, missing_requirement
    from vfmpc.model.predictor import choose_device

    check_backend(args.backend)
    try:
        device = choose_device(args.device)
    except RuntimeError as exc:
        raise ValueError(f"device: {exc}") from None
    if device.type == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise ValueError(f"device: {args.device} requested but torch sees no CUDA device")
    if args.backend not in ("auto", "eager"):
        problem = missing_requirement(args.backend, device)
        if problem is not None:
            raise ValueError(str(BackendUnavailable(problem)))
