"""How a :class:`~vfmpc.model.predictor.VideoPredictor` runs its rollout.

* ``eager``: :class:`~vfmpc.model.rollout.FlowRollout` in PyTorch, op by op, with the shifted
  CDNA operator (``apply_cdna_shifted``; the artefacts are checked against the grouped-convolution
  one, ``apply_cdna``, which training uses).
* ``compiled``: the rollout exported with ``torch.export`` (M a dynamic dimension, H
  unrolled) and compiled ahead of time by TorchInductor (AOTInductor, weights frozen into
  the code) into one ``.pt2`` package per horizon. Loading a cached package takes well under a
  second; building one takes minutes on a 2-core CPU, once per checkpoint, horizon and torch
  version.
* ``onnx``: the same exported rollout run by ONNX Runtime's CPU provider (the ``vfmpc[onnx]``
  extra), one ``.onnx`` file per horizon.
* ``auto``: the first of :data:`AUTO_ORDER` that is installed, builds, and reproduces eager
  on this machine (``$VFMPC_BACKEND`` overrides the choice).

Artefacts live in the cache (``vfmpc.model.cache``), named by a key of everything the
compiled graph depends on: the weights, the source of the network and rollout modules, the
build settings, the library versions and the CPU. Each one is checked against eager on random
inputs after it is built, and then stamped; a file whose bytes no longer match its stamp (or
that has none) is checked again when it is loaded. One that fails to load or to agree is
deleted and built again, so a stale, foreign or truncated file costs a rebuild, never a wrong
answer, and a warm start costs no check.
"""
from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import io
import logging
import os
import shutil
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from vfmpc.model import cdna as cdna_module
from vfmpc.model import rollout as rollout_module
from vfmpc.model.cache import (artefact_key, build_atomically, cache_root, discard, is_verified, machine_tag,
                               mark_verified, model_digest)
from vfmpc.model.cdna import CONTEXT_FRAMES, apply_cdna_shifted
from vfmpc.model.rollout import FlowRollout, output_names

BACKENDS = ("eager", "compiled", "onnx")
BACKEND_CHOICES = ("auto", *BACKENDS)
# What "auto" tries, in order. benches/model_speed.py on the shared 2-core VM (README, "Model
# speed"), ten-mask checkpoint: compiled beat eager 1.37-1.44x in CPU time at 1 thread (how
# vfmpc runs there) and 1.39-1.57x at 2 contended threads; ONNX Runtime was 0.82-0.92x at 1
# thread and 0.90-0.99x at 2, so it only serves where no C++ compiler is.
AUTO_ORDER = ("compiled", "onnx", "eager")
BACKEND_ENV = "VFMPC_BACKEND"
# A built artefact must reproduce eager's outputs this closely (float32, same operator).
VERIFY_ATOL = 1e-4
# The dynamic sample dimension of an exported rollout: any M in [1, MAX_SAMPLES].
MAX_SAMPLES = 4096
# Bump when the exported graph changes in a way the key does not see (the key sees the source
# of GRAPH_MODULES, the build settings and the versions).
ARTEFACT_FORMAT = 1
# The modules whose code is the exported graph: an edit to either gives new artefact names.
GRAPH_MODULES = (cdna_module, rollout_module)

Outputs = tuple[np.ndarray, ...]
Runner = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], Outputs]


def graph_source_digest() -> str:
    """SHA-256 of the source of GRAPH_MODULES."""
    h = hashlib.sha256()
    for module in GRAPH_MODULES:
        h.update(Path(module.__file__).read_bytes())
    return h.hexdigest()


class BackendUnavailable(RuntimeError):
    """A backend that cannot run here: a missing package, no compiler, an unsupported device.
    The message is one line that says what to install."""


def check_backend(name: Any) -> str:
    if not isinstance(name, str) or name not in BACKEND_CHOICES:
        raise ValueError(f"backend must be one of {', '.join(BACKEND_CHOICES)}; got {name!r}")
    return name


def missing_requirement(name: str, device: torch.device) -> str | None:
    """Why backend `name` cannot run on `device` here, or None if it can."""
    if name == "onnx":
        if device.type != "cpu":
            return f"backend 'onnx' runs on the CPU only (ONNX Runtime's CPU provider), not on {device}"
        for package in ("onnxruntime", "onnx", "onnxscript"):
            if importlib.util.find_spec(package) is None:
                return f"backend 'onnx' needs the package {package}: pip install 'vfmpc[onnx]'"
    if name == "compiled" and device.type == "cpu":
        compiler = os.environ.get("CXX") or "g++"
        if shutil.which(compiler) is None and shutil.which("c++") is None:
            return "backend 'compiled' needs a C++ compiler (g++) for TorchInductor: apt-get install g++"
    return None


def _numpy_outputs(outputs: Sequence[Any]) -> Outputs:
    return tuple(np.ascontiguousarray(o.detach().cpu().numpy() if isinstance(o, torch.Tensor) else o) for o in outputs)


class EagerBackend:
    name = "eager"

    def __init__(self, rollout: FlowRollout) -> None:
        self.rollout = rollout

    def prepare(self, horizon: int) -> None:
        return None

    def __call__(self, context_images: torch.Tensor, context_states: torch.Tensor, actions: torch.Tensor) -> Outputs:
        with torch.inference_mode():
            return _numpy_outputs(self.rollout(context_images, context_states, actions))


# Sample counts every artefact is checked at: small and odd, neither the export's example (40)
# nor a size the exporter special-cases (0, 1).
VERIFY_SAMPLES = (2, 5)


def verification_inputs(model: torch.nn.Module, horizon: int, samples: int,
                        device: torch.device) -> tuple[torch.Tensor, ...]:
    """Seeded random context frames (made the way predict_flows makes them, from uint8) and
    `samples` action sequences."""
    cfg = model.config
    gen = torch.Generator().manual_seed(1234 + horizon + samples)
    frames = torch.randint(0, 256, (CONTEXT_FRAMES, cfg.image_size, cfg.image_size, 3), generator=gen, dtype=torch.uint8)
    images = frames.permute(0, 3, 1, 2).float().div_(255.0)
    states = torch.randn(CONTEXT_FRAMES, cfg.state_dim, generator=gen)
    actions = torch.rand(samples, horizon, cfg.action_dim, generator=gen) * 2 - 1
    return images.to(device), states.to(device), actions.to(device)


class ArtefactBackend:
    """A backend that runs a built file per horizon, cached on disk (compiled, onnx)."""

    name = ""
    suffix = ""
    # Seconds a build took on the 2-core VM (¼-width model), for the first run's message.
    typical_build_s = 0

    def __init__(self, rollout: FlowRollout, device: torch.device, announce: Callable[[str], None] | None = None) -> None:
        reason = missing_requirement(self.name, device)
        if reason is not None:
            raise BackendUnavailable(reason)
        self.rollout = rollout
        self.device = device
        self.announce = announce or (lambda msg: print(msg, file=sys.stderr, flush=True))
        model = rollout.model
        self.digest = model_digest(model, model.config.to_json())
        self.graph_digest = graph_source_digest()
        self.reference = FlowRollout(model).eval()  # eager, with the grouped-convolution operator
        self.export_module = FlowRollout(model, apply_cdna_shifted).eval()
        self.runners: dict[int, Runner] = {}
        self.build_seconds: dict[int, float] = {}

    # -- subclass hooks
    def versions(self) -> dict[str, str]:
        return {"torch": torch.__version__}

    def settings(self) -> dict[str, Any]:
        """The build's settings (part of the key)."""
        return {}

    def build(self, path: Path, horizon: int) -> None:
        raise NotImplementedError

    def load(self, path: Path) -> Runner:
        raise NotImplementedError

    # -- shared
    def artefact_path(self, horizon: int) -> Path:
        key = artefact_key(
            backend=self.name, format=ARTEFACT_FORMAT, model=self.digest, horizon=horizon, max_samples=MAX_SAMPLES,
            machine=machine_tag(self.device), versions=self.versions(), graph=self.graph_digest,
            settings=self.settings(),
        )
        return cache_root() / f"{self.name}-H{horizon}-{key}{self.suffix}"

    def example_inputs(self, horizon: int, samples: int = 40) -> tuple[torch.Tensor, ...]:
        images, states, actions = verification_inputs(self.rollout.model, horizon, samples, self.device)
        return images.contiguous(), states, actions

    def verify(self, runner: Runner, horizon: int) -> str | None:
        """None if `runner` reproduces eager on seeded random inputs at each of
        VERIFY_SAMPLES, else what differs."""
        for samples in VERIFY_SAMPLES:
            inputs = verification_inputs(self.rollout.model, horizon, samples, self.device)
            with torch.inference_mode():
                expected = _numpy_outputs(self.reference(*inputs))
            got = self._run(runner, *inputs)
            if len(got) != len(expected):
                return f"{len(got)} outputs, expected {len(expected)}"
            for name, a, b in zip(output_names(self.rollout.model), got, expected):
                if a.shape != b.shape:
                    return f"{name} has shape {a.shape}, expected {b.shape} at M={samples}"
                err = float(np.max(np.abs(a - b))) if a.size else 0.0
                if not err <= VERIFY_ATOL:
                    return f"{name} differs from eager by {err:.3g} at M={samples}"
        return None

    @staticmethod
    def _run(runner: Runner, *inputs: torch.Tensor) -> Outputs:
        # Compiled code assumes the strides it was traced with (contiguous): a permuted view
        # (predict_flows' context frames) would be read wrongly, not rejected.
        return runner(*(t.contiguous() for t in inputs))

    def _load_verified(self, path: Path, horizon: int) -> Runner | None:
        """The runner of the cached artefact at `path`, checked against eager unless its stamp
        vouches for these very bytes; None (and the file removed) if it fails."""
        try:
            runner = self.load(path)
            problem = None
            if not is_verified(path):
                problem = self.verify(runner, horizon)
                if problem is None:
                    mark_verified(path)
        except Exception as exc:  # a truncated or foreign file fails in the loader's own way
            problem = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        if problem is None:
            return runner
        warnings.warn(f"vfmpc: cached {self.name} model {path} is stale or corrupt ({problem}); rebuilding it",
                      RuntimeWarning, stacklevel=3)
        discard(path)
        return None

    def prepare(self, horizon: int, samples: Sequence[int] = ()) -> float:
        """Load or build the artefact for `horizon`; returns the seconds spent building (0 if cached)."""
        if horizon in self.runners:
            return 0.0
        path = self.artefact_path(horizon)
        runner = self._load_verified(path, horizon) if path.exists() else None
        spent = 0.0
        if runner is None:
            sizes = " and ".join(f"M={m}" for m in samples) if samples else "any M"
            self.announce(
                f"vfmpc: {self.verb} the model for {sizes} at H={horizon}, once, about {self.typical_build_s} s "
                f"on a 2-core CPU (cached in {path.parent})"
            )
            start = time.perf_counter()
            build_atomically(path, lambda tmp: self.build(tmp, horizon))
            spent = time.perf_counter() - start
            runner = self.load(path)
            problem = self.verify(runner, horizon)
            if problem is not None:
                discard(path)
                raise RuntimeError(f"the freshly built {self.name} model does not reproduce eager ({problem})")
            mark_verified(path)
            self.announce(f"vfmpc: built in {spent:.0f} s")
        self.runners[horizon] = runner
        self.build_seconds[horizon] = spent
        return spent

    verb = "building"

    def __call__(self, context_images: torch.Tensor, context_states: torch.Tensor, actions: torch.Tensor) -> Outputs:
        horizon = int(actions.shape[1])
        self.prepare(horizon, (int(actions.shape[0]),))
        return self._run(self.runners[horizon], context_images, context_states, actions)

    def _export(self, horizon: int) -> torch.export.ExportedProgram:
        samples = torch.export.Dim("M", min=1, max=MAX_SAMPLES)
        with torch.no_grad():
            return torch.export.export(
                self.export_module, self.example_inputs(horizon), dynamic_shapes=({}, {}, {0: samples}), strict=False
            )


# AOTInductor's settings (part of the artefact key): the weights frozen into the code
# (constant-folded, convolutions prepacked for oneDNN); tanh as 2/(1+exp(-2x))-1 instead of
# SLEEF's tanh, and the group norms' variance in two passes instead of Welford's one (which
# divides per element). On the ten-mask checkpoint at M=20, 1 thread, the two together took the
# package from 147-153 to 131-139 ms of CPU, outputs within 5e-6 of eager (README, "Model speed").
# `vfmpc train --compile` compiles with the two kernel settings too (freezing needs no grad):
# 1.12x [1.09-1.13] eager per step with them, batch 16, 1 thread (README, "Model speed").
CPU_KERNEL_CONFIGS: dict[str, Any] = {
    "cpp.use_decompose_tanh": True,
    "cpp.use_two_step_variance_threshold": 1 << 20,
}
INDUCTOR_CONFIGS: dict[str, Any] = {"freezing": True, **CPU_KERNEL_CONFIGS}


class CompiledBackend(ArtefactBackend):
    name = "compiled"
    suffix = ".pt2"
    verb = "compiling"
    typical_build_s = 250

    def settings(self) -> dict[str, Any]:
        return {"inductor": INDUCTOR_CONFIGS}

    def build(self, path: Path, horizon: int) -> None:
        # Inductor's own cache under ours, so a rebuild of the same graph reuses compiled kernels.
        os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", str(cache_root() / "inductor"))
        program = self._export(horizon)
        # Inductor freezes only a graph compiled without autograd: with grad enabled "freezing"
        # is ignored, and every call re-lays the conv weights out and runs them unpacked.
        with torch.no_grad():
            torch._inductor.aoti_compile_and_package(program, package_path=str(path),
                                                     inductor_configs=dict(INDUCTOR_CONFIGS))

    def load(self, path: Path) -> Runner:
        # The package's C++ loader directly: torch._inductor.aoti_load_package wraps the same
        # loader but first imports all of inductor (6 s of a 10-s start-up on the loaded VM).
        loader_class = getattr(getattr(torch._C, "_aoti", None), "AOTIModelPackageLoader", None)
        if loader_class is None:  # a torch without it: the public, slower-to-import way
            compiled = torch._inductor.aoti_load_package(str(path))
            call = lambda *inputs: compiled(*inputs)  # noqa: E731
        else:
            index = -1 if self.device.type == "cpu" else (self.device.index or 0)
            loader = loader_class(str(path), "model", False, 1, index)
            call = lambda *inputs: loader.run(list(inputs))  # noqa: E731

        def run(context_images: torch.Tensor, context_states: torch.Tensor, actions: torch.Tensor) -> Outputs:
            with torch.inference_mode():
                return _numpy_outputs(call(context_images, context_states, actions))

        return run


class OnnxBackend(ArtefactBackend):
    name = "onnx"
    suffix = ".onnx"
    verb = "exporting"
    typical_build_s = 150

    def versions(self) -> dict[str, str]:
        import onnxruntime

        return {"torch": torch.__version__, "onnxruntime": onnxruntime.__version__}

    def build(self, path: Path, horizon: int) -> None:
        import onnx

        program = self._export(horizon)
        # The exporter narrates each stage on stdout and logs that torchvision is absent; the
        # user is told once what is being built (prepare), not that.
        onnx_logger = logging.getLogger("torch.onnx")
        level = onnx_logger.level
        onnx_logger.setLevel(logging.ERROR)
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                onnx_program = torch.onnx.export(program, dynamo=True, optimize=True, verbose=False)
        finally:
            onnx_logger.setLevel(level)
        onnx.save(onnx_program.model_proto, str(path))

    def load(self, path: Path) -> Runner:
        import onnxruntime as ort

        # One session per torch thread count, made when first needed: ONNX Runtime fixes its
        # pool's size when a session is made, and the predictor's threads follow torch's.
        sessions: dict[int, Any] = {}

        def session_for(threads: int) -> Any:
            if threads not in sessions:
                options = ort.SessionOptions()
                options.intra_op_num_threads = threads
                options.inter_op_num_threads = 1
                options.log_severity_level = 3
                # Idle pool threads sleep rather than spin on cores that other jobs need (as
                # torch's do, OMP_WAIT_POLICY=PASSIVE: vfmpc/__init__.py).
                options.add_session_config_entry("session.intra_op.allow_spinning", "0")
                sessions[threads] = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
            return sessions[threads]

        names = [i.name for i in session_for(torch.get_num_threads()).get_inputs()]

        def run(context_images: torch.Tensor, context_states: torch.Tensor, actions: torch.Tensor) -> Outputs:
            feed = {n: t.detach().cpu().numpy() for n, t in zip(names, (context_images, context_states, actions))}
            outputs = session_for(torch.get_num_threads()).run(None, feed)
            return tuple(np.ascontiguousarray(o) for o in outputs)

        return run


ARTEFACT_BACKENDS = {"compiled": CompiledBackend, "onnx": OnnxBackend}
