"""The planning interface of the video model: ``load_predictor`` → ``VideoPredictor`` whose
``predict_flows`` turns two context frames and M sampled action sequences into the flows the
Rust planner propagates designated pixels with.

The context frames are the same for all M samples. The first context step and the image
encoder of the second do not see the actions, so they run once at batch 1; their recurrent
state and skip activations are then broadcast (views, no copies) to the M samples, and only
the action-dependent rest of the network runs at batch M.
"""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from vfmpc.errors import InputError
from vfmpc.model.backends import (
    ARTEFACT_BACKENDS,
    AUTO_ORDER,
    BACKEND_ENV,
    MAX_SAMPLES,
    ArtefactBackend,
    BackendUnavailable,
    EagerBackend,
    check_backend,
)
from vfmpc.model.cdna import CDNA, CDNAConfig, CONTEXT_FRAMES, LSTMStates, apply_cdna_shifted, expand_batch
from vfmpc.model.checkpoint import load_model
from vfmpc.model.rollout import FlowRollout, output_names


def configure_threads() -> int:
    """Size torch's intra-op pool from VFMPC_THREADS (the same knob as the Rust pool)."""
    raw = os.environ.get("VFMPC_THREADS")
    if raw is not None and raw.strip():
        try:
            n = int(raw)
        except ValueError:
            raise InputError(f"VFMPC_THREADS must be a positive integer, got {raw!r}") from None
        if n < 1:
            raise InputError(f"VFMPC_THREADS must be a positive integer, got {raw!r}")
        if torch.get_num_threads() != n:
            torch.set_num_threads(n)
    return torch.get_num_threads()


def choose_device(device: str | torch.device | None) -> torch.device:
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        chosen = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise InputError(f"device: {device!r} is not a torch device (cpu, cuda, cuda:1, ...)") from exc
    if chosen.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device: {device!r} asks for CUDA, which this machine's torch cannot use")
    if chosen.type == "cuda" and chosen.index is not None and chosen.index >= torch.cuda.device_count():
        raise InputError(f"device: {device!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return chosen


@dataclass
class FlowPrediction:
    """predict_flows' result; every array is float32 and C-contiguous.

    CDNA: kernels [M, H, C, k, k], masks [M, H, C+1, h, w], flows None.
    DNA:  flows [M, H, h, w, k, k], kernels and masks None.
    """

    images: np.ndarray  # [M, H, h, w, 3] in [0, 1]
    states: np.ndarray  # [M, H, S]
    kernels: np.ndarray | None = None
    masks: np.ndarray | None = None
    flows: np.ndarray | None = None


def _check_array(name: str, value: Any, dtype: type, ndim: int) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    if not isinstance(value, np.ndarray):
        raise TypeError(f"{name} must be a numpy array, got {type(value).__name__}")
    if value.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {value.shape}")
    if value.dtype != dtype:
        if dtype is np.uint8 or not np.issubdtype(value.dtype, np.number):
            raise TypeError(f"{name} must have dtype {np.dtype(dtype).name}, got {value.dtype}")
        value = value.astype(dtype)
    if np.issubdtype(value.dtype, np.floating) and not np.all(np.isfinite(value)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return value


class VideoPredictor:
    """A trained CDNA network in inference mode, with the planner's interface."""

    def __init__(
        self, model: CDNA, device: str | torch.device | None = None, source: str = "", backend: str = "eager"
    ) -> None:
        """`backend`: "eager", "compiled", "onnx" or "auto" (see ``vfmpc.model.backends``).
        BackendUnavailable if the named one cannot run here (the message says what to install)."""
        check_backend(backend)
        configure_threads()
        self.device = choose_device(device)
        self.model = model.to(self.device).eval()
        self.source = source
        self.requested_backend = backend
        self._eager = EagerBackend(FlowRollout(self.model, apply_cdna_shifted).eval())
        self._backend: EagerBackend | ArtefactBackend = self._eager
        self._failed: set[tuple[str, int]] = set()  # (backend, horizon) that failed: served eager
        self._warned_samples = False
        self._auto_candidates: list[str] = []
        if backend == "auto":
            chosen = os.environ.get(BACKEND_ENV, "").strip()
            if chosen:
                check_backend(chosen)
            self._auto_candidates = [chosen] if chosen and chosen != "auto" else list(AUTO_ORDER)
            self._next_auto_candidate()
        elif backend != "eager":
            self._backend = ARTEFACT_BACKENDS[backend](self._eager.rollout, self.device)

    def _next_auto_candidate(self) -> None:
        """Move "auto" to its next candidate that can run here (eager always can)."""
        while self._auto_candidates:
            name = self._auto_candidates.pop(0)
            if name == "eager":
                break
            try:
                self._backend = ARTEFACT_BACKENDS[name](self._eager.rollout, self.device)
                return
            except BackendUnavailable:
                continue
        self._backend = self._eager

    @property
    def backend(self) -> str:
        """The backend that runs predict_flows now ("auto" resolved)."""
        return self._backend.name

    def backend_for(self, horizon: int) -> str:
        """The backend that serves `horizon`-step rollouts: ``backend``, or "eager" where its
        build or run failed for that horizon."""
        return "eager" if (self._backend.name, horizon) in self._failed else self._backend.name

    def prepare(self, horizon: int, samples: tuple[int, ...] = ()) -> float:
        """Load or build what the backend needs for `horizon`-step rollouts now, so that the
        first plan does not pay for it (every M is served; `samples` only names the planner's
        sizes in the first run's message). Returns the seconds spent building."""
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
        while self._backend is not self._eager and (self._backend.name, horizon) not in self._failed:
            backend = self._backend
            try:
                return backend.prepare(horizon, tuple(samples))
            except BackendUnavailable:
                raise
            except Exception as exc:
                self._backend_failed(backend, horizon, exc)
        return 0.0

    def _backend_failed(self, backend: ArtefactBackend, horizon: int, exc: Exception) -> None:
        """A build or run failed: "auto" moves on to its next candidate; a named backend serves
        this horizon through eager from now on. Either way with a warning, never a wrong answer."""
        reason = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        if self.requested_backend == "auto":
            warnings.warn(f"vfmpc: backend {backend.name!r} failed ({reason}); trying the next one", RuntimeWarning,
                          stacklevel=4)
            self._next_auto_candidate()
        else:
            self._failed.add((backend.name, horizon))
            warnings.warn(f"vfmpc: backend {backend.name!r} failed at H={horizon} ({reason}); running eager",
                          RuntimeWarning, stacklevel=4)

    def _rollout(self, images: torch.Tensor, states: torch.Tensor, actions: torch.Tensor) -> tuple[np.ndarray, ...]:
        samples, horizon = int(actions.shape[0]), int(actions.shape[1])
        while self._backend is not self._eager and (self._backend.name, horizon) not in self._failed:
            backend = self._backend
            if samples > MAX_SAMPLES:
                if not self._warned_samples:
                    self._warned_samples = True
                    warnings.warn(f"vfmpc: M={samples} exceeds the {MAX_SAMPLES} samples a {backend.name} model "
                                  "serves; running eager", RuntimeWarning, stacklevel=3)
                break
            try:
                return backend(images, states, actions)
            except BackendUnavailable:
                raise
            except Exception as exc:
                self._backend_failed(backend, horizon, exc)
        return self._eager(images, states, actions)

    @property
    def config(self) -> CDNAConfig:
        return self.model.config

    @property
    def image_size(self) -> int:
        return self.config.image_size

    @property
    def action_dim(self) -> int:
        return self.config.action_dim

    @property
    def state_dim(self) -> int:
        return self.config.state_dim

    def _validate(self, context_images: Any, context_states: Any, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cfg = self.config
        images = _check_array("context_images", context_images, np.uint8, 4)
        if images.shape != (CONTEXT_FRAMES, cfg.image_size, cfg.image_size, 3):
            raise ValueError(
                f"context_images must have shape ({CONTEXT_FRAMES}, {cfg.image_size}, {cfg.image_size}, 3), "
                f"got {images.shape}"
            )
        states = _check_array("context_states", context_states, np.float32, 2)
        if states.shape != (CONTEXT_FRAMES, cfg.state_dim):
            raise ValueError(f"context_states must have shape ({CONTEXT_FRAMES}, {cfg.state_dim}), got {states.shape}")
        acts = _check_array("actions", actions, np.float32, 3)
        if acts.shape[0] < 1 or acts.shape[1] < 1 or acts.shape[2] != cfg.action_dim:
            raise ValueError(f"actions must have shape (M >= 1, H >= 1, {cfg.action_dim}), got {acts.shape}")
        return images, states, acts

    def predict_flows(self, context_images: Any, context_states: Any, actions: Any, share_context: bool = True) -> FlowPrediction:
        """Roll the model out for each of the M action sequences from the same two context
        frames. context_images uint8 [2, h, w, 3], context_states float32 [2, S],
        actions float32 [M, H, A]. The context runs once at batch 1 (``FlowRollout``) on the
        predictor's backend. `share_context=False` runs the context at batch M, step by step
        in eager PyTorch (the naive way; same numbers, kept for the benchmark and as the
        reference the backends are tested against)."""
        images, states, acts = self._validate(context_images, context_states, actions)
        dev = self.device
        ctx_img = torch.from_numpy(images).to(dev).permute(0, 3, 1, 2).float().div_(255.0)  # [2, 3, h, w]
        ctx_state = torch.from_numpy(states).to(dev)
        act = torch.from_numpy(acts).to(dev)
        if share_context:
            outputs = self._rollout(ctx_img, ctx_state, act)
        else:
            outputs = self._naive_rollout(ctx_img, ctx_state, act)
        return FlowPrediction(**dict(zip(output_names(self.model), outputs)))

    def _naive_rollout(self, ctx_img: torch.Tensor, ctx_state: torch.Tensor, act: torch.Tensor) -> tuple[np.ndarray, ...]:
        m, horizon = act.shape[:2]
        model = self.model
        with torch.inference_mode():
            images = expand_batch(ctx_img.unsqueeze(0), m)  # [M, 2, 3, h, w]
            states = expand_batch(ctx_state.unsqueeze(0), m)
            lstm: LSTMStates = model.initial_states()
            _, lstm = model.step(images[:, 0], states[:, 0], act.new_zeros(m, act.shape[2]), lstm)
            image, state = images[:, 1], states[:, 1]
            steps = []
            for t in range(horizon):
                out, lstm = model.step(image, state, act[:, t], lstm)
                image, state = out.image, out.state
                steps.append(out)
            result = [torch.stack([s.image for s in steps], 1).permute(0, 1, 3, 4, 2).clamp(0.0, 1.0),
                      torch.stack([s.state for s in steps], 1)]
            if self.config.transform == "cdna":
                result += [torch.stack([s.kernels for s in steps], 1), torch.stack([s.masks for s in steps], 1)]
            else:
                result.append(torch.stack([s.flows for s in steps], 1))
            return tuple(np.ascontiguousarray(r.cpu().numpy()) for r in result)


def load_predictor(
    checkpoint: str | os.PathLike[str] = "default", device: str | torch.device | None = None, backend: str = "auto"
) -> VideoPredictor:
    """A VideoPredictor from a checkpoint path, or "default" for the shipped one. `backend`:
    "auto" (the fastest that runs here, see ``vfmpc.model.backends``), "eager", "compiled", "onnx"."""
    check_backend(backend)
    model, _ = load_model(checkpoint, device="cpu")
    return VideoPredictor(model, device=device, source=str(checkpoint), backend=backend)
