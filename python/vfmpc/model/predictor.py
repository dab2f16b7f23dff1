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
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from vfmpc.errors import InputError
from vfmpc.model.cdna import CDNA, CDNAConfig, CONTEXT_FRAMES, Encoded, LSTMStates, expand_batch
from vfmpc.model.checkpoint import load_model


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

    def __init__(self, model: CDNA, device: str | torch.device | None = None, source: str = "") -> None:
        configure_threads()
        self.device = choose_device(device)
        self.model = model.to(self.device).eval()
        self.source = source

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
        actions float32 [M, H, A]. `share_context=False` runs the context at batch M (the naive
        way; same numbers, kept for the benchmark and the equivalence test)."""
        images, states, acts = self._validate(context_images, context_states, actions)
        m, horizon, _ = acts.shape
        cfg = self.config
        dev = self.device
        with torch.inference_mode():
            ctx_img = torch.from_numpy(images).to(dev).permute(0, 3, 1, 2).float().div_(255.0)  # [2, 3, h, w]
            ctx_state = torch.from_numpy(states).to(dev)
            act = torch.from_numpy(acts).to(dev)
            batch = 1 if share_context else m
            ctx_img = expand_batch(ctx_img.unsqueeze(0), batch)  # [b, 2, 3, h, w]
            ctx_state = expand_batch(ctx_state.unsqueeze(0), batch)

            model = self.model
            lstm: LSTMStates = model.initial_states()
            zero_action = act.new_zeros(batch, cfg.action_dim)
            _, lstm = model.step(ctx_img[:, 0], ctx_state[:, 0], zero_action, lstm)
            enc = model.encode(ctx_img[:, 1], lstm)
            image, state = ctx_img[:, 1], ctx_state[:, 1]
            if share_context:
                enc = Encoded(
                    enc0=expand_batch(enc.enc0, m),
                    enc1=expand_batch(enc.enc1, m),
                    enc2=expand_batch(enc.enc2, m),
                    states=[None if s is None else (expand_batch(s[0], m), expand_batch(s[1], m)) for s in enc.states],
                )
                image, state = expand_batch(image, m), expand_batch(state, m)

            # Outputs are written straight into [M, H, ...] buffers: one copy per step, none at the end.
            h = w = cfg.image_size
            k, c = cfg.kernel_size, cfg.num_masks
            out_images = torch.empty(m, horizon, h, w, 3, device=dev)
            out_states = torch.empty(m, horizon, cfg.state_dim, device=dev)
            if cfg.transform == "cdna":
                out_kernels = torch.empty(m, horizon, c, k, k, device=dev)
                out_masks = torch.empty(m, horizon, c + 1, h, w, device=dev)
            else:
                out_flows = torch.empty(m, horizon, h, w, k, k, device=dev)
            for t in range(horizon):
                if t > 0:
                    enc = model.encode(image, lstm)
                step, lstm = model.decode(enc, image, state, act[:, t])
                image, state = step.image, step.state
                out_images[:, t] = image.permute(0, 2, 3, 1)
                out_states[:, t] = state
                if cfg.transform == "cdna":
                    out_kernels[:, t] = step.kernels
                    out_masks[:, t] = step.masks
                else:
                    out_flows[:, t] = step.flows
            out_images.clamp_(0.0, 1.0)  # the flow keeps [0, 1]; this only removes rounding

            def to_numpy(t: torch.Tensor) -> np.ndarray:
                return np.ascontiguousarray(t.cpu().numpy())  # no-op on CPU tensors

            if cfg.transform == "cdna":
                return FlowPrediction(
                    images=to_numpy(out_images),
                    states=to_numpy(out_states),
                    kernels=to_numpy(out_kernels),
                    masks=to_numpy(out_masks),
                )
            return FlowPrediction(images=to_numpy(out_images), states=to_numpy(out_states), flows=to_numpy(out_flows))


def load_predictor(checkpoint: str | os.PathLike[str] = "default", device: str | torch.device | None = None) -> VideoPredictor:
    """A VideoPredictor from a checkpoint path, or "default" for the shipped one."""
    model, _ = load_model(checkpoint, device="cpu")
    return VideoPredictor(model, device=device, source=str(checkpoint))
