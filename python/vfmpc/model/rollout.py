"""The planner's forward pass as one traceable module: what every inference backend runs.

``FlowRollout(model)(context_images, context_states, actions)`` is ``predict_flows`` without
the numpy boundary: the two context frames go through the network once at batch 1, their
skip activations are broadcast (views) to the M samples, and H decode steps run at batch M;
the recurrent states stay at batch 1 while they are still the context's (the first decode,
the second encode), and those steps convolve them once for all samples. It takes and returns
tensors only, with no Python state that depends on the values, so ``torch.compile``,
``torch.export`` and the ONNX exporter see the whole rollout as one graph (H unrolled, M a
dynamic dimension).
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from vfmpc.model.cdna import CDNA, CDNAOperator, Encoded, apply_cdna, expand_batch

# Output names in order; DNA models return (images, states, flows).
CDNA_OUTPUTS = ("images", "states", "kernels", "masks")
DNA_OUTPUTS = ("images", "states", "flows")


def output_names(model: CDNA) -> tuple[str, ...]:
    return CDNA_OUTPUTS if model.config.transform == "cdna" else DNA_OUTPUTS


class FlowRollout(nn.Module):
    """context_images [2, 3, h, w] float in [0, 1], context_states [2, S], actions [M, H, A] →
    images [M, H, h, w, 3] (clamped to [0, 1]), states [M, H, S], then kernels
    [M, H, C, k, k] and masks [M, H, C+1, h, w] (CDNA) or flows [M, H, h, w, k, k] (DNA).

    `cdna_operator` is how the CDNA flow is applied (``apply_cdna`` or ``apply_cdna_shifted``)."""

    def __init__(self, model: CDNA, cdna_operator: CDNAOperator = apply_cdna) -> None:
        super().__init__()
        self.model = model
        self.cdna_operator = cdna_operator

    def forward(self, context_images: Tensor, context_states: Tensor, actions: Tensor) -> tuple[Tensor, ...]:
        model = self.model
        m, horizon = actions.shape[0], actions.shape[1]
        first_image, image = context_images[0:1], context_images[1:2]
        first_state, state = context_states[0:1], context_states[1:2]
        zero_action = actions.new_zeros(1, actions.shape[2])
        _, lstm = model.step(first_image, first_state, zero_action, model.initial_states(), self.cdna_operator)
        enc = model.encode(image, lstm)
        # The recurrent states stay at batch 1 for as long as they are the context's: LSTMs
        # 5-7 until the first decode, LSTMs 1-4 until the second encode; those steps run the
        # recurrent half of their gate convolutions once (``shared_states``).
        enc = Encoded(enc0=expand_batch(enc.enc0, m), enc1=expand_batch(enc.enc1, m),
                      enc2=expand_batch(enc.enc2, m), states=enc.states)
        image, state = expand_batch(image, m), expand_batch(state, m)
        steps = []
        for t in range(horizon):
            if t > 0:
                enc = model.encode(image, lstm, shared_states=t == 1)
            out, lstm = model.decode(enc, image, state, actions[:, t], self.cdna_operator, shared_states=t == 0)
            image, state = out.image, out.state
            steps.append(out)
        images = torch.stack([s.image for s in steps], dim=1).permute(0, 1, 3, 4, 2)
        states = torch.stack([s.state for s in steps], dim=1)
        # The flow keeps images in [0, 1]; the clamp only removes rounding.
        images = images.clamp(0.0, 1.0).contiguous()
        if model.config.transform == "cdna":
            kernels = torch.stack([s.kernels for s in steps], dim=1)  # type: ignore[misc]
            masks = torch.stack([s.masks for s in steps], dim=1)  # type: ignore[misc]
            return images, states, kernels, masks
        return images, states, torch.stack([s.flows for s in steps], dim=1)  # type: ignore[misc]
