"""Checkpoint files: one torch.save'd dict of tensors and plain Python values, so that every
load can use ``torch.load(weights_only=True)`` (no arbitrary unpickling).

Two kinds share the format: a *weights* checkpoint (format, version, config JSON, model
state_dict) that ``load_predictor`` reads, and a *training* checkpoint that adds the optimiser
state, the step and the RNG states so ``vfmpc train --resume`` continues exactly.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from vfmpc.errors import InputError, InputNotFoundError
from vfmpc.files import atomic_write
from vfmpc.model.cdna import CDNA, CDNAConfig

FORMAT = "vfmpc-cdna"
VERSION = 1
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "default.pt"


class CheckpointError(InputError):
    """A checkpoint file that cannot be read, is not a vfmpc checkpoint, or does not match."""


def resolve_checkpoint(path: str | os.PathLike[str]) -> Path:
    """"default" → the checkpoint shipped inside the package; anything else a file path."""
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"checkpoint must be a path or 'default', got {type(path).__name__}")
    if str(path) == "default":
        if not DEFAULT_WEIGHTS.is_file():
            raise CheckpointError(f"the shipped default checkpoint is missing: {DEFAULT_WEIGHTS}")
        return DEFAULT_WEIGHTS
    p = Path(path)
    if not p.is_file():
        raise InputNotFoundError(f"checkpoint not found: {p}")
    return p


def atomic_torch_save(obj: Any, path: str | os.PathLike[str]) -> None:
    """``torch.save`` through ``atomic_write``: a kill mid-write never leaves a truncated
    checkpoint behind."""
    with atomic_write(path) as tmp:
        torch.save(obj, tmp)


def weights_payload(config: CDNAConfig, model_state: dict[str, torch.Tensor]) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "version": VERSION,
        "config": config.to_json(),
        "model": {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in model_state.items()},
    }


def save_weights(path: str | os.PathLike[str], config: CDNAConfig, model_state: dict[str, torch.Tensor]) -> None:
    atomic_torch_save(weights_payload(config, model_state), path)


def read_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Load and validate the common fields; CheckpointError with the reason otherwise."""
    p = resolve_checkpoint(path)
    try:
        payload = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for truncated/garbage/unsafe files
        # torch's own message advises loading with weights_only=False, which would run
        # whatever code the file holds: never pass it on.
        reason = ("it holds Python objects besides tensors and plain values, which vfmpc does not unpickle"
                  if "Unsupported global" in str(e) else "not a file torch.save wrote, or a truncated one")
        raise CheckpointError(f"{p}: not a readable checkpoint ({reason})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{p}: not a vfmpc CDNA checkpoint (missing format tag {FORMAT!r})")
    if payload.get("version") != VERSION:
        raise CheckpointError(f"{p}: checkpoint version {payload.get('version')!r}, this vfmpc reads {VERSION}")
    for key in ("config", "model"):
        if key not in payload:
            raise CheckpointError(f"{p}: checkpoint lacks {key!r}")
    try:
        payload["config"] = CDNAConfig.from_json(payload["config"])
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"{p}: invalid model config: {e}") from e
    return payload


def load_model_state(model: CDNA, state: dict[str, Any], source: str | os.PathLike[str]) -> None:
    """load_state_dict with a message that names what does not fit."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong = sorted(
        f"{k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}"
        for k in set(own) & set(state)
        if not isinstance(state[k], torch.Tensor) or state[k].shape != own[k].shape
    )
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"missing {missing[:5]}")
        if unexpected:
            parts.append(f"unexpected {unexpected[:5]}")
        if wrong:
            parts.append(f"wrong shapes {wrong[:5]}")
        raise CheckpointError(f"{source}: weights do not match the model config ({'; '.join(parts)})")
    model.load_state_dict(state)


def load_model(path: str | os.PathLike[str], device: torch.device | str = "cpu") -> tuple[CDNA, dict[str, Any]]:
    """Build the network from a checkpoint's config and load its weights."""
    payload = read_checkpoint(path)
    model = CDNA(payload["config"])
    load_model_state(model, payload["model"], path)
    return model.to(device), payload
