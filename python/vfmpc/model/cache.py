"""The on-disk cache of compiled and exported models.

One folder, ``$VFMPC_CACHE`` or else ``$XDG_CACHE_HOME/vfmpc`` or ``~/.cache/vfmpc``. Every
artefact is named by a key that hashes everything its validity depends on: the weights and
config (the model digest), the library versions, the device and CPU, and the shapes it was
built for. A changed checkpoint or an upgraded torch therefore looks up a different file
instead of loading a stale one; a file that fails to load or to reproduce eager's outputs is
deleted and rebuilt by the caller. An artefact that has reproduced eager once gets a stamp
beside it (``<name>.verified``: its name and SHA-256), and is then loaded without running
that check again for as long as its bytes are the ones stamped.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import torch

from vfmpc.files import write_text_atomic

CACHE_ENV = "VFMPC_CACHE"


def cache_root() -> Path:
    """The cache folder (not created here)."""
    explicit = os.environ.get(CACHE_ENV)
    if explicit:
        return Path(explicit).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "vfmpc"


def model_digest(model: torch.nn.Module, config_json: str) -> str:
    """SHA-256 of the config and every parameter and buffer, in name order."""
    h = hashlib.sha256(config_json.encode())
    for name, t in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(str(t.dtype).encode())
        h.update(repr(tuple(t.shape)).encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def machine_tag(device: torch.device) -> str:
    """What compiled code depends on beyond the model: the device kind and, on the CPU, the
    instruction set inductor generated code for (a cache copied to an older CPU must miss)."""
    if device.type == "cuda":
        major, minor = torch.cuda.get_device_capability(device)
        return f"cuda-sm{major}{minor}-{torch.version.cuda}"
    # The CPU's feature flags, not inductor's ISA probe: that one compiles a test program
    # (a minute on a loaded 2-core machine), which a cache lookup must not cost.
    flags = ""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1] for line in f if line.startswith(("flags", "Features"))), "")
    except OSError:
        pass
    digest = hashlib.sha256(" ".join(sorted(flags.split())).encode()).hexdigest()[:12]
    return f"cpu-{platform.machine()}-{digest}"


def artefact_key(**parts: Any) -> str:
    """A short stable name for the artefact that `parts` (JSON-able values) describe."""
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def build_atomically(path: Path, build: Callable[[Path], None]) -> None:
    """Run ``build(tmp)`` into a temporary file beside `path`, then rename it into place, so
    that a killed build never leaves a truncated artefact under the final name."""
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_abandoned_builds(path.parent)
    # The temporary name keeps the suffix: some writers insist on it (AOTInductor's ".pt2").
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        build(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


ABANDONED_AFTER_S = 6 * 3600  # no build takes this long: such a temporary file is a killed build's


def remove_abandoned_builds(folder: Path) -> None:
    now = time.time()
    for tmp in folder.glob(".*.tmp*"):
        try:
            if now - tmp.stat().st_mtime > ABANDONED_AFTER_S:
                tmp.unlink()
        except OSError:  # removed meanwhile by another process
            pass


def file_digest(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def stamp_path(path: Path) -> Path:
    return path.with_name(path.name + ".verified")


def mark_verified(path: Path) -> None:
    """Record that the artefact at `path`, as its bytes are now, reproduced eager. The stamp
    names the artefact too, so a stamp copied along with an artefact to another key does not
    vouch for it there."""
    write_text_atomic(stamp_path(path), f"{path.name} {file_digest(path)}\n")


def is_verified(path: Path) -> bool:
    """Whether `path` holds exactly the bytes that ``mark_verified`` recorded under its name."""
    try:
        return stamp_path(path).read_text().split() == [path.name, file_digest(path)]
    except OSError:
        return False


def discard(path: Path) -> None:
    """Remove a stale or corrupt artefact and its stamp (another process may have removed
    them already)."""
    for p in (path, stamp_path(path)):
        try:
            p.unlink()
        except FileNotFoundError:
            pass
