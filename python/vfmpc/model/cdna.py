"""The CDNA action-conditioned video prediction network (Finn, Goodfellow & Levine 2016) with
the changes of Finn & Levine 2017: layer normalisation after every layer and C masks
(num_masks; 5 by default as in the paper's code, the shipped checkpoint has 10).

One call of :meth:`CDNA.step` consumes the current image, state and action and returns the
flow that maps the current image to the next one, the next image (that flow applied to the
current image) and the next state. The flow is the operator of docs/ARCHITECTURE.md

    P'(y,x) = m0(y,x)·P(y,x) + Σ_c m_c(y,x) · Σ_{i,j} K_c(i,j) · P(y+i−r, x+j−r)

(zero padding, cross-correlation like ``F.conv2d(padding=r)``), the very operator that
``vfmpc.propagate_cdna`` applies to designated pixels; with ``transform="dna"`` the flow is a
per-pixel kernel field ``F[h, w, k, k]`` instead (``vfmpc.propagate_dense``).

The network is split at the point where the action enters (the 8×8 bottleneck for 64×64
images): :meth:`CDNA.encode` runs the action-independent image encoder of one step and
:meth:`CDNA.decode` the rest. The planner exploits that split to run the context once for
all sampled action sequences (see ``vfmpc.model.predictor``).
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any, Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# Full-size widths of the seven conv-LSTMs (Finn et al. 2016); `width` scales them.
FULL_LSTM_WIDTHS = (32, 32, 64, 64, 128, 64, 32)
# The ReLU-shift normalisation of Finn et al.: kernels are relu(x - eps) + eps, then
# normalised, so they are strictly positive and sum to one.
KERNEL_EPS = 1e-5
TRANSFORMS = ("cdna", "dna")
KERNEL_NORMS = ("relu", "softmax")
# Frames the model sees before the first planned action (the paper's I_{0:1}, x_{0:1}).
CONTEXT_FRAMES = 2


@dataclass(frozen=True)
class CDNAConfig:
    """Everything that fixes the network's shape; stored in every checkpoint as JSON."""

    image_size: int = 64
    action_dim: int = 2
    state_dim: int = 3
    width: float = 1.0
    num_masks: int = 5  # C: kernel-transformed copies; the masks have C + 1 channels
    kernel_size: int = 5  # k
    transform: str = "cdna"  # "cdna" (C shared kernels + masks) or "dna" (per-pixel kernels)
    kernel_norm: str = "relu"  # "relu" (ReLU + eps, then divide by the sum) or "softmax"
    lstm_widths: tuple[int, ...] = field(init=False)

    def __post_init__(self) -> None:
        if not isinstance(self.image_size, int) or self.image_size < 8 or self.image_size % 8:
            raise ValueError(f"image_size must be a positive multiple of 8, got {self.image_size!r}")
        for name in ("action_dim", "state_dim", "num_masks"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if not isinstance(self.kernel_size, int) or self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be a positive odd integer, got {self.kernel_size!r}")
        if not isinstance(self.width, (int, float)) or not 0 < self.width <= 16:
            raise ValueError(f"width must be in (0, 16], got {self.width!r}")
        if self.transform not in TRANSFORMS:
            raise ValueError(f"transform must be one of {TRANSFORMS}, got {self.transform!r}")
        if self.kernel_norm not in KERNEL_NORMS:
            raise ValueError(f"kernel_norm must be one of {KERNEL_NORMS}, got {self.kernel_norm!r}")
        widths = tuple(max(1, round(c * self.width)) for c in FULL_LSTM_WIDTHS)
        object.__setattr__(self, "lstm_widths", widths)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.pop("lstm_widths")
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "CDNAConfig":
        if not isinstance(d, dict):
            raise TypeError(f"config must be a dict, got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(cls) if f.init}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"config has unknown keys {sorted(unknown)}")
        return cls(**d)

    @classmethod
    def from_json(cls, text: str) -> "CDNAConfig":
        return cls.from_dict(json.loads(text))


def layer_norm(channels: int) -> nn.GroupNorm:
    """Layer norm over (channels, height, width) per sample with a per-channel gain and bias,
    as tf.contrib.layers.layer_norm applies it to NHWC feature maps."""
    return nn.GroupNorm(1, channels)


class ConvLSTMCell(nn.Module):
    """Convolutional LSTM (Shi et al. 2015) as in Finn et al.: one 5×5 convolution of the
    concatenated input and hidden state gives the four gates; forget bias 1."""

    def __init__(self, in_channels: int, channels: int, filter_size: int = 5) -> None:
        super().__init__()
        self.channels = channels
        self.gates = nn.Conv2d(in_channels + channels, 4 * channels, filter_size, padding=filter_size // 2)

    def forward(self, x: Tensor, state: tuple[Tensor, Tensor] | None,
                shared_state: bool = False) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        """`shared_state`: the state (h, c) has batch 1 and stands for every sample of `x`
        (the planner's context); the gate convolution is then split along its input channels,
        ``W ⋆ [x; h] = W_x ⋆ x + W_h ⋆ h``, so that its recurrent part runs once instead of
        once per sample (the same sum, other rounding)."""
        if state is None:
            zeros = x.new_zeros(x.shape[0], self.channels, x.shape[2], x.shape[3])
            state = (zeros, zeros)
        h, c = state
        if shared_state:
            if h.shape[0] != 1:
                raise ValueError(f"shared_state: the state must have batch 1, got {h.shape[0]}")
            weight, pad = self.gates.weight, self.gates.padding
            inputs = x.shape[1]
            gates = F.conv2d(x, weight[:, :inputs], self.gates.bias, padding=pad) + F.conv2d(
                h, weight[:, inputs:], None, padding=pad)
        else:
            gates = self.gates(torch.cat([x, h], dim=1))
        i, j, f, o = gates.chunk(4, dim=1)
        c = c * torch.sigmoid(f + 1.0) + torch.sigmoid(i) * torch.tanh(j)
        h = torch.tanh(c) * torch.sigmoid(o)
        return h, (h, c)


def normalise_kernels(logits: Tensor, kind: str, dim: tuple[int, ...]) -> Tensor:
    """Non-negative kernels that sum to one over `dim`."""
    if kind == "softmax":
        flat = logits.flatten(start_dim=min(dim))
        return torch.softmax(flat, dim=-1).view_as(logits)
    positive = F.relu(logits - KERNEL_EPS) + KERNEL_EPS
    return positive / positive.sum(dim=dim, keepdim=True)


def apply_cdna(image: Tensor, kernels: Tensor, masks: Tensor) -> Tensor:
    """The CDNA flow operator (docs/ARCHITECTURE.md) on a batch of images.

    image [B, ch, h, w], kernels [B, C, k, k], masks [B, C+1, h, w] → [B, ch, h, w]:
    ``m0·I + Σ_c m_c·(K_c ⋆ I)`` with each kernel applied to every colour channel
    (a grouped cross-correlation with zero padding r = k // 2).
    """
    b, ch, h, w = image.shape
    c, k = kernels.shape[1], kernels.shape[-1]
    # One group per (sample, colour channel); each group has that sample's C kernels.
    weight = kernels.unsqueeze(1).expand(b, ch, c, k, k).reshape(b * ch * c, 1, k, k)
    moved = F.conv2d(image.reshape(1, b * ch, h, w), weight, padding=k // 2, groups=b * ch)
    moved = moved.view(b, ch, c, h, w)
    return masks[:, :1] * image + (masks[:, 1:].unsqueeze(1) * moved).sum(dim=2)


def apply_cdna_shifted(image: Tensor, kernels: Tensor, masks: Tensor) -> Tensor:
    """:func:`apply_cdna` computed another way: the masks and kernels first make one
    per-pixel kernel field ``W(y,x,i,j) = Σ_c m_c(y,x)·K_c(i,j)``, then the k·k shifted copies
    of the image are summed with it. Same operator, other rounding (≈1e-7). It is what every
    inference backend runs: its batch is an ordinary dimension (the grouped convolution above
    has batch × channels groups, which an ONNX graph with a dynamic batch cannot express), a
    compiler fuses the k·k shifted multiply-adds into one loop, and in eager PyTorch it costs a
    third of the grouped convolution when C is 10 (the field is made once for the three colour
    channels, and the multiply-adds accumulate in place).
    """
    b, ch, h, w = image.shape
    c, k = kernels.shape[1], kernels.shape[-1]
    r = k // 2
    field = torch.bmm(kernels.reshape(b, c, k * k).transpose(1, 2), masks[:, 1:].reshape(b, c, h * w))
    field = field.view(b, k * k, 1, h, w)
    padded = F.pad(image, (r, r, r, r))
    out = masks[:, :1] * image
    for i in range(k):
        for j in range(k):
            out.addcmul_(field[:, i * k + j], padded[:, :, i : i + h, j : j + w])
    return out


CDNAOperator = Callable[[Tensor, Tensor, Tensor], Tensor]


def apply_dna(image: Tensor, flows: Tensor) -> Tensor:
    """The dense flow operator (docs/ARCHITECTURE.md): image [B, ch, h, w], flows [B, h, w, k, k] →
    ``I'(y,x) = Σ_{i,j} F(y,x,i,j) · I(y+i−r, x+j−r)``, as k·k shifted copies of the zero-padded
    image multiplied by their flow weight and summed in place: a fifth of the time of unfolding
    the image into [B, ch, k·k, h, w] patches (no patch tensor, no col2im in the backward)."""
    b, ch, h, w = image.shape
    k = flows.shape[-1]
    r = k // 2
    weights = flows.reshape(b, h, w, k * k).permute(0, 3, 1, 2).unsqueeze(2)  # [B, k·k, 1, h, w]
    padded = F.pad(image, (r, r, r, r))
    out = weights[:, 0] * padded[:, :, :h, :w]
    for n in range(1, k * k):
        i, j = divmod(n, k)
        out = out.addcmul_(weights[:, n], padded[:, :, i : i + h, j : j + w])
    return out


@dataclass
class StepOutput:
    """One predicted step. `kernels`/`masks` for CDNA, `flows` for DNA."""

    image: Tensor  # [B, 3, h, w]
    state: Tensor  # [B, S]
    kernels: Tensor | None = None  # [B, C, k, k]
    masks: Tensor | None = None  # [B, C+1, h, w]
    flows: Tensor | None = None  # [B, h, w, k, k]


# Recurrent state: one (h, c) pair per conv-LSTM, None before the first step.
LSTMStates = list[tuple[Tensor, Tensor] | None]


@dataclass
class Encoded:
    """The action-independent part of one step: the encoder activations that the decoder needs
    (the bottleneck input and the two skip connections) and the updated encoder LSTM states."""

    enc0: Tensor  # [B, c1, h/2, w/2]   skip connection at 32×32
    enc1: Tensor  # [B, c2, h/4, w/4]   skip connection at 16×16
    enc2: Tensor  # [B, c4, h/8, w/8]   bottleneck features before the action is tiled in
    states: LSTMStates  # LSTMs 1–4 updated, 5–7 as they were


def expand_batch(t: Tensor, batch: int) -> Tensor:
    """Repeat a batch-1 tensor `batch` times (a view, no copy)."""
    return t.expand(batch, *t.shape[1:])


class CDNA(nn.Module):
    def __init__(self, config: CDNAConfig) -> None:
        super().__init__()
        self.config = config
        c1, c2, c3, c4, c5, c6, c7 = config.lstm_widths
        a_s = config.action_dim + config.state_dim
        k = config.kernel_size
        self.enc0 = nn.Conv2d(3, c1, 5, stride=2, padding=2)
        self.norm0 = layer_norm(c1)
        self.lstm1, self.norm1 = ConvLSTMCell(c1, c1), layer_norm(c1)
        self.lstm2, self.norm2 = ConvLSTMCell(c1, c2), layer_norm(c2)
        self.enc1 = nn.Conv2d(c2, c2, 3, stride=2, padding=1)
        self.lstm3, self.norm3 = ConvLSTMCell(c2, c3), layer_norm(c3)
        self.lstm4, self.norm4 = ConvLSTMCell(c3, c4), layer_norm(c4)
        self.enc2 = nn.Conv2d(c4, c4, 3, stride=2, padding=1)
        self.enc3 = nn.Conv2d(c4 + a_s, c4, 1)  # after the action and state are tiled in
        self.lstm5, self.norm5 = ConvLSTMCell(c4, c5), layer_norm(c5)
        self.enc4 = nn.ConvTranspose2d(c5, c5, 3, stride=2, padding=1, output_padding=1)
        self.lstm6, self.norm6 = ConvLSTMCell(c5, c6), layer_norm(c6)
        self.enc5 = nn.ConvTranspose2d(c6 + c2, c6, 3, stride=2, padding=1, output_padding=1)
        self.lstm7, self.norm7 = ConvLSTMCell(c6, c7), layer_norm(c7)
        self.enc6 = nn.ConvTranspose2d(c7 + c1, c7, 3, stride=2, padding=1, output_padding=1)
        self.norm8 = layer_norm(c7)
        if config.transform == "cdna":
            bottleneck = c5 * (config.image_size // 8) ** 2
            self.kernel_head = nn.Linear(bottleneck, config.num_masks * k * k)
            self.mask_head = nn.Conv2d(c7, config.num_masks + 1, 1)
        else:
            self.flow_head = nn.Conv2d(c7, k * k, 1)
        self.state_head = nn.Linear(a_s, config.state_dim)

    @property
    def num_lstms(self) -> int:
        return 7

    def initial_states(self) -> LSTMStates:
        return [None] * self.num_lstms

    def encode(self, image: Tensor, states: LSTMStates, shared_states: bool = False) -> Encoded:
        """Action-independent encoder of one step. image [B, 3, h, w] in [0, 1].
        `shared_states`: the states of LSTMs 1–4 have batch 1 and stand for all B samples
        (``ConvLSTMCell.forward``'s `shared_state`)."""
        states = list(states)
        enc0 = F.relu(self.norm0(self.enc0(image)))
        h1, states[0] = self.lstm1(enc0, states[0], shared_states)
        h1 = self.norm1(h1)
        h2, states[1] = self.lstm2(h1, states[1], shared_states)
        h2 = self.norm2(h2)
        enc1 = F.relu(self.enc1(h2))
        h3, states[2] = self.lstm3(enc1, states[2], shared_states)
        h3 = self.norm3(h3)
        h4, states[3] = self.lstm4(h3, states[3], shared_states)
        h4 = self.norm4(h4)
        enc2 = F.relu(self.enc2(h4))
        return Encoded(enc0=enc0, enc1=enc1, enc2=enc2, states=states)

    def decode(
        self, enc: Encoded, image: Tensor, state: Tensor, action: Tensor, cdna_operator: CDNAOperator = apply_cdna,
        shared_states: bool = False,
    ) -> tuple[StepOutput, LSTMStates]:
        """The rest of one step: tile action and state into the bottleneck, decode the flow and
        apply it to `image` [B, 3, h, w]. state [B, S], action [B, A]. `cdna_operator`:
        :func:`apply_cdna` or :func:`apply_cdna_shifted` (the same operator). `shared_states`:
        the states of LSTMs 5–7 have batch 1 and stand for all B samples."""
        states = list(enc.states)
        state_action = torch.cat([action, state], dim=1)
        bottleneck = enc.enc2
        smear = state_action[:, :, None, None].expand(-1, -1, *bottleneck.shape[2:])
        enc3 = F.relu(self.enc3(torch.cat([bottleneck, smear], dim=1)))
        h5, states[4] = self.lstm5(enc3, states[4], shared_states)
        h5 = self.norm5(h5)
        enc4 = F.relu(self.enc4(h5))
        h6, states[5] = self.lstm6(enc4, states[5], shared_states)
        h6 = torch.cat([self.norm6(h6), enc.enc1], dim=1)  # skip connection at 16×16
        enc5 = F.relu(self.enc5(h6))
        h7, states[6] = self.lstm7(enc5, states[6], shared_states)
        h7 = torch.cat([self.norm7(h7), enc.enc0], dim=1)  # skip connection at 32×32
        enc6 = F.relu(self.norm8(self.enc6(h7)))
        next_state = self.state_head(state_action)
        k = self.config.kernel_size
        if self.config.transform == "cdna":
            logits = self.kernel_head(h5.flatten(start_dim=1)).view(-1, self.config.num_masks, k, k)
            kernels = normalise_kernels(logits, self.config.kernel_norm, dim=(2, 3))
            masks = torch.softmax(self.mask_head(enc6), dim=1)
            out = StepOutput(cdna_operator(image, kernels, masks), next_state, kernels=kernels, masks=masks)
        else:
            logits = self.flow_head(enc6).permute(0, 2, 3, 1).reshape(-1, *image.shape[2:], k, k)
            flows = normalise_kernels(logits, self.config.kernel_norm, dim=(3, 4))
            out = StepOutput(apply_dna(image, flows), next_state, flows=flows)
        return out, states

    def step(
        self, image: Tensor, state: Tensor, action: Tensor, states: LSTMStates, cdna_operator: CDNAOperator = apply_cdna
    ) -> tuple[StepOutput, LSTMStates]:
        return self.decode(self.encode(image, states), image, state, action, cdna_operator)

    def rollout(
        self,
        images: Tensor,
        states: Tensor,
        actions: Tensor,
        ground_truth_mask: "GroundTruthChooser | Tensor | None" = None,
    ) -> list[StepOutput]:
        """Predict frames CONTEXT_FRAMES … L−1 of a sequence.

        images [B, L, 3, h, w], states [B, L, S], actions [B, L−1, A] with ``actions[:, t]``
        taken at frame t. The first context frame is fed with a zero action (the action before
        the context is not part of the planning interface) and its prediction is discarded;
        from frame 1 on each step t predicts frame t+1 from action t. Frames after the context
        are the model's own predictions, or the ground truth where `ground_truth_mask(t)`
        (a bool tensor [B]) says so — scheduled sampling in training. `ground_truth_mask` may
        also be those masks drawn up front (``GroundTruthChooser.draw``): a bool tensor
        [L − CONTEXT_FRAMES, B] whose row t − CONTEXT_FRAMES is frame t's; a compiled step
        takes that form (no random draws inside the graph).
        Returns the L − CONTEXT_FRAMES predicted steps.
        """
        b, length = images.shape[:2]
        ctx = CONTEXT_FRAMES
        if length <= ctx:
            raise ValueError(f"sequence length {length} must exceed the {ctx} context frames")
        lstm = self.initial_states()
        zero_action = actions.new_zeros(b, actions.shape[-1])
        image, state = images[:, 0], states[:, 0]
        outputs: list[StepOutput] = []
        for t in range(length - 1):
            out, lstm = self.step(image, state, zero_action if t == 0 else actions[:, t], lstm)
            if t >= ctx - 1:
                outputs.append(out)
            nxt = t + 1
            if nxt < ctx:
                image, state = images[:, nxt], states[:, nxt]
            elif ground_truth_mask is not None:
                use_gt = ground_truth_mask[nxt - ctx] if isinstance(ground_truth_mask, Tensor) else ground_truth_mask(nxt)
                sel = use_gt.view(-1, 1, 1, 1)
                image = torch.where(sel, images[:, nxt], out.image)
                state = torch.where(use_gt.view(-1, 1), states[:, nxt], out.state)
            else:
                image, state = out.image, out.state
        return outputs


    # DistributedDataParallel synchronises gradients of what forward() computes.
    forward = rollout


class GroundTruthChooser:
    """Scheduled sampling (Bengio et al. 2015) as Finn et al. use it: at training step `it`
    exactly round(B · k / (k + exp(it / k))) samples of the batch see the ground truth frame,
    the rest their own prediction; which ones is drawn anew for each frame."""

    def __init__(self, batch: int, iteration: int, k: float, generator: torch.Generator, device: torch.device) -> None:
        self.num_ground_truth = ground_truth_count(batch, iteration, k)
        self.batch = batch
        self.generator = generator
        self.device = device

    def __call__(self, frame: int) -> Tensor:
        order = torch.randperm(self.batch, generator=self.generator)
        mask = torch.zeros(self.batch, dtype=torch.bool)
        mask[order[: self.num_ground_truth]] = True
        return mask.to(self.device)

    def draw(self, length: int) -> Tensor:
        """The masks of frames CONTEXT_FRAMES … length−1 at once, [length − CONTEXT_FRAMES, B]:
        the same draws, in the same order, that calling this chooser frame by frame makes."""
        return torch.stack([self(frame) for frame in range(CONTEXT_FRAMES, length)])


def ground_truth_count(batch: int, iteration: int, k: float) -> int:
    """Finn et al.'s inverse-sigmoid schedule; k = inf means always the ground truth."""
    if k == float("inf"):
        return batch
    exponent = iteration / k
    if exponent > 700:  # exp would overflow; the fraction is 0 long before
        return 0
    return int(round(batch * k / (k + math.exp(exponent))))


def split_masks(state: dict[str, Tensor], config: CDNAConfig, num_masks: int,
                generator: torch.Generator, noise: float = 1e-3) -> dict[str, Tensor]:
    """The weights of a CDNA with ``num_masks`` masks that predicts what a trained one with
    ``config.num_masks`` masks predicts (Net2Net-style, Chen et al. 2016), so that fine-tuning
    starts from the trained model instead of from scratch.

    Kernel channel ``c`` of the trained model is copied into new channels ``C + c``,
    ``2C + c``, …; the copies share its mask logit less ``log(copies)``, so their masks sum to
    the old mask and, with equal kernels, the prediction is unchanged. The copies' kernel
    weights get Gaussian noise of ``noise`` × the weights' standard deviation so that they can
    grow apart; the prediction then differs only by that noise. The identity channel is
    untouched."""
    old = config.num_masks
    if config.transform != "cdna":
        raise ValueError(f"num_masks: only a CDNA model has masks, this one is {config.transform!r}")
    if not isinstance(num_masks, int) or num_masks < old:
        raise ValueError(f"num_masks: must be an integer >= the trained model's {old}, got {num_masks!r}")
    k2 = config.kernel_size ** 2
    source = [c % old for c in range(num_masks)]  # new kernel channel -> trained channel
    copies = torch.bincount(torch.tensor(source), minlength=old).to(torch.float32)
    out = dict(state)
    kw, kb = state["kernel_head.weight"], state["kernel_head.bias"]
    rows = torch.cat([torch.arange(c * k2, (c + 1) * k2) for c in source])
    new_kw, new_kb = kw[rows].clone(), kb[rows].clone()
    scale = noise * float(kw.std())
    new_kw[old * k2:] += scale * torch.randn(new_kw[old * k2:].shape, generator=generator)
    out["kernel_head.weight"], out["kernel_head.bias"] = new_kw, new_kb
    mw, mb = state["mask_head.weight"], state["mask_head.bias"]
    channels = torch.tensor([0] + [c + 1 for c in source])
    new_mb = mb[channels].clone()
    new_mb[1:] -= torch.log(copies[torch.tensor(source)])
    out["mask_head.weight"], out["mask_head.bias"] = mw[channels].clone(), new_mb
    return out


def transfer_trunk(state: dict[str, Tensor], config: CDNAConfig, target: CDNAConfig,
                   target_state: dict[str, Tensor]) -> dict[str, Tensor]:
    """The weights of a model of ``target`` config whose conv-LSTM trunk (every layer but the
    transform heads) is the trained ``state``'s, and whose heads are ``target_state``'s (its
    fresh initialisation): a DNA model started from a trained CDNA's image features, so that
    training only has to learn the per-pixel kernels on top of them. The two configs may differ
    only in ``transform`` and ``num_masks``."""
    if dataclasses.replace(config, transform=target.transform, num_masks=target.num_masks) != target:
        raise ValueError(f"init: only transform and num_masks may differ to copy a trunk; "
                         f"trained {config.to_dict()}, this run {target.to_dict()}")
    heads = ("kernel_head.", "mask_head.", "flow_head.")
    out = {}
    for key, value in target_state.items():
        if key.startswith(heads):
            out[key] = value
        elif key not in state or state[key].shape != value.shape:
            raise ValueError(f"init: the trained weights have no {key} {tuple(value.shape)} to copy")
        else:
            out[key] = state[key]
    return out


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
