"""Image-prediction metrics: PSNR and SSIM per frame, and open-loop rollouts of the model
scored against the ground truth and the copy-last-frame baseline.

PSNR at horizon H is the mean of the per-frame PSNR over predicted steps 1…H; SSIM likewise
(Wang et al. 2004 with an 11×11 Gaussian window, σ = 1.5, K1 = 0.01, K2 = 0.03, valid
window positions only, averaged over colour channels — the tf.image.ssim definition).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from vfmpc.model.cdna import CDNA, CONTEXT_FRAMES

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_K1, SSIM_K2 = 0.01, 0.03
MIN_MSE = 1e-10  # PSNR of a perfect frame is capped at 100 dB


def psnr(pred: Tensor, target: Tensor) -> Tensor:
    """Per-frame PSNR in dB for images in [0, 1]; reduces the last three axes."""
    mse = ((pred - target) ** 2).mean(dim=(-3, -2, -1))
    return 10.0 * torch.log10(1.0 / mse.clamp_min(MIN_MSE))


def _gaussian_window(device: torch.device, dtype: torch.dtype) -> Tensor:
    x = torch.arange(SSIM_WINDOW, device=device, dtype=dtype) - (SSIM_WINDOW - 1) / 2
    g = torch.exp(-(x**2) / (2 * SSIM_SIGMA**2))
    g = g / g.sum()
    return torch.outer(g, g)


def ssim(pred: Tensor, target: Tensor) -> Tensor:
    """Per-frame SSIM for images [..., ch, h, w] in [0, 1] (h, w ≥ 11)."""
    lead = pred.shape[:-3]
    ch, h, w = pred.shape[-3:]
    if h < SSIM_WINDOW or w < SSIM_WINDOW:
        raise ValueError(f"ssim needs images of at least {SSIM_WINDOW}×{SSIM_WINDOW}, got {h}×{w}")
    x = pred.reshape(-1, 1, h, w)
    y = target.reshape(-1, 1, h, w)
    win = _gaussian_window(pred.device, pred.dtype)[None, None]
    mu_x, mu_y = F.conv2d(x, win), F.conv2d(y, win)
    sxx = F.conv2d(x * x, win) - mu_x**2
    syy = F.conv2d(y * y, win) - mu_y**2
    sxy = F.conv2d(x * y, win) - mu_x * mu_y
    c1, c2 = SSIM_K1**2, SSIM_K2**2
    s = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (sxx + syy + c2))
    return s.mean(dim=(-2, -1)).reshape(*lead, ch).mean(dim=-1)


@dataclass
class RolloutScores:
    """Per-sequence, per-step scores [B, H] of the model and of copy-last-frame."""

    model_psnr: Tensor
    model_ssim: Tensor
    copy_psnr: Tensor
    copy_ssim: Tensor
    model_mse: Tensor


def rollout_predictions(model: CDNA, images: Tensor, states: Tensor, actions: Tensor) -> tuple[Tensor, list]:
    """Open-loop predictions (own frames fed back) of frames 2…L−1: [B, L−2, 3, h, w]."""
    outputs = model.rollout(images, states, actions)
    return torch.stack([o.image for o in outputs], dim=1), outputs


def score_rollout(model: CDNA, images: Tensor, states: Tensor, actions: Tensor) -> RolloutScores:
    """images [B, L, 3, h, w] in [0, 1], states [B, L, S], actions [B, L−1, A]."""
    with torch.no_grad():
        pred, _ = rollout_predictions(model, images, states, actions)
        pred = pred.clamp(0.0, 1.0)
        target = images[:, CONTEXT_FRAMES:]
        copy = images[:, CONTEXT_FRAMES - 1 : CONTEXT_FRAMES].expand_as(target)
        return RolloutScores(
            model_psnr=psnr(pred, target),
            model_ssim=ssim(pred, target),
            copy_psnr=psnr(copy, target),
            copy_ssim=ssim(copy, target),
            model_mse=((pred - target) ** 2).mean(dim=(-3, -2, -1)),
        )
