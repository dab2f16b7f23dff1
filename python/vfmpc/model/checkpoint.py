"""Checkpoint files: one torch.save'd dict of tensors and plain Python values, so that every
load can use ``torch.load(weights_only=True)`` (no arbitrary unpickling).

Two kinds share the format: a *weights* checkpoint (format, version, config JSON, model
state_dict) that ``load_predictor`` reads, and a *training* checkpoint that adds the optimiser
state, the step and the RNG states so ``vfmpc train --resume`` continues exactly.

A training run keeps both, of the same step, under stable names in its folder
(``save_run_state``): ``checkpoint.pt`` and ``model.pt`` are symbolic links into
``state/latest/``, and ``state/latest`` is itself a link to the folder of the last saved
step. A save writes a new step folder, then replaces ``state/latest`` in one rename, so a kill
at any moment leaves both names on the same step, old or new (docs/RELIABILITY.md).
"""
from __future__ import annotations

import os
import secrets
import shutil
from pathlib import Path
from typing import Any

import torch

from vfmpc import files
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


STATE_DIR = "state"  # run/state/step-<step>-<tag>/ holds one step's files
LATEST = "latest"  # run/state/latest -> the step folder both stable names resolve through


def _fsync_dir(path: Path) -> None:
    """The folder's entries (a rename, a new link) survive a power loss too."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _link(target: str, link: Path) -> None:
    """``link`` -> ``target`` (relative), replacing what ``link`` was in one rename."""
    tmp = files.temporary_name(link)
    tmp.unlink(missing_ok=True)
    os.symlink(target, tmp)
    os.replace(tmp, link)


def _can_link(folder: Path) -> bool:
    """Whether ``folder``'s file system supports symbolic links (a probe link)."""
    probe = files.temporary_name(folder / ".link-probe")
    try:
        os.symlink("probe", probe)
    except OSError:
        return False
    probe.unlink()
    return True


def _current_step_dir(state: Path) -> Path | None:
    latest = state / LATEST
    return state / os.readlink(latest) if latest.is_symlink() else None


def prepare_run_dir(out: Path, names: tuple[str, ...]) -> list[Path]:
    """At the start of a run (main rank, before anything is written): remove what killed
    writes left in ``out`` (temporary files, step folders ``state/latest`` does not point to)
    and make the stable ``names`` links if a kill came before them. Returns what was removed."""
    out, state = Path(out), Path(out) / STATE_DIR
    removed = files.remove_stale_temporaries(out)
    if state.is_dir():
        removed += files.remove_stale_temporaries(state)
        current = _current_step_dir(state)
        for step_dir in state.glob("step-*"):
            if current is None or step_dir.name != current.name:
                shutil.rmtree(step_dir, ignore_errors=True)
                removed.append(step_dir)
        if current is not None:
            for name in names:
                if not (out / name).exists() and not (out / name).is_symlink():
                    _link(f"{STATE_DIR}/{LATEST}/{name}", out / name)
    return removed


def save_run_state(out: Path, step: int, payloads: dict[str, dict[str, Any]]) -> None:
    """Writes ``payloads`` (file name -> torch payload, e.g. checkpoint.pt and model.pt) of
    one step so that their stable names in ``out`` switch to the new step together (see the
    module doc). Without symbolic links (some file systems) the files are written one after
    the other under their names instead."""
    out, state = Path(out), Path(out) / STATE_DIR
    out.mkdir(parents=True, exist_ok=True)
    if not _can_link(out):
        for name, payload in payloads.items():
            atomic_torch_save(payload, out / name)
        return
    step_dir = state / f"step-{step:08d}-{secrets.token_hex(4)}"
    step_dir.mkdir(parents=True)
    for name, payload in payloads.items():
        atomic_torch_save(payload, step_dir / name)
    _fsync_dir(step_dir)
    legacy = []
    for name in payloads:  # the stable names, once per run folder (dangling until the first switch)
        target, link = f"{STATE_DIR}/{LATEST}/{name}", out / name
        if link.is_symlink() and os.readlink(link) == target:
            continue
        if link.exists() and not link.is_symlink():
            legacy.append(name)  # a file written by an older vfmpc: replaced after the switch
        else:
            _link(target, link)
    previous = _current_step_dir(state)
    _link(step_dir.name, state / LATEST)  # the switch: one rename moves every name at once
    _fsync_dir(state)
    for name in legacy:
        _link(f"{STATE_DIR}/{LATEST}/{name}", out / name)
    _fsync_dir(out)
    if previous is not None and previous.name != step_dir.name:
        shutil.rmtree(previous, ignore_errors=True)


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
