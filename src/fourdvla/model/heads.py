"""The action heads: what turns the language model's reading of the prompt into an action chunk.

Every head sees the same ``ActionPrefix`` (the prompt's embeddings up to and including the
action query, the last token) and offers the same two calls:

- ``loss(prefix, targets)`` -> (the prediction this pass gave, or None; loss terms), for
  (B, chunk, 7) normalised targets (gripper 0 open / 1 closed). The terms always hold "loss",
  "translation", "rotation" and "gripper" (what the trainer logs);
- ``predict(prefix)`` -> (B, chunk, 7) normalised actions: translation and rotation in the
  units of the targets, and in the gripper slot a score whose sign is the decision (> 0
  closed), which is all the policy reads of it.

The heads (``FourDVLAConfig.head``; the appendix's "Action heads" ablation):

- "mlp" (the paper's): a two-layer MLP on the query's last hidden state regresses all
  chunk x 7 values at once, trained with the paper's loss (``action_loss``); one pass.
- "autoregressive" (OpenVLA's): each dimension of each action is one token. A value in [-1, 1]
  falls in one of 256 equal bins, and bin b is the token ``vocab_size - 1 - b``, the last 256
  ids of the tokenizer's base vocabulary in OpenVLA's reversed order. (OpenVLA's own
  ``np.digitize`` over 256 edges leaves 255 usable bins; here all 256 are.) The gripper enters
  as 2 g - 1, so it is bin 0 or 255. Training: cross-entropy by teacher forcing, the bin tokens
  appended after the query; inference: greedy decoding, one token per dimension, chunk x 7
  language-model steps reusing the key/value cache. The language-model head is dropped from
  the backbone, so ``logits`` plays its rows for those 256 ids.
- "diffusion": a conditional denoiser (an MLP with a timestep embedding) on the query's last
  hidden state, trained with the DDPM epsilon loss over the whole chunk (gripper as 2 g - 1),
  sampled with DDIM (``fourdvla.model.ddim``) from noise drawn from torch's global generator
  (seed it for repeatable actions).

The autoregressive and diffusion heads model values in [-1, 1]: the bounds_q99 targets. Values
beyond (droid_scale pretraining targets) are clipped to that range.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from fourdvla.model.ddim import DDIMSchedule
from fourdvla.observation import ACTION_DIM

ACTION_BINS = 256
GRIPPER = 6
TIME_FEATURES = 128


def action_loss(
    prediction: torch.Tensor, target: torch.Tensor, lambda_d: float, eps: float
) -> dict[str, torch.Tensor]:
    """The paper's loss (section 3.4) on (..., 7) normalised actions, averaged over the batch.

    L = ||dx^ - dx||_2 + ||dtheta^ - dtheta||_2 + BCE(g^, g) + lambda_d ||d(dx^) - d(dx)||_2 with
    d(x) = x / (||x||_2 + eps). The norms are Euclidean norms (not squared), as printed.
    ``prediction[..., 6]`` is the gripper logit; ``target[..., 6]`` is 0 (open) or 1 (closed).
    """
    prediction, target = prediction.float(), target.float()

    def direction(x):
        return x / (x.norm(dim=-1, keepdim=True) + eps)

    terms = {
        "translation": (prediction[..., :3] - target[..., :3]).norm(dim=-1).mean(),
        "rotation": (prediction[..., 3:6] - target[..., 3:6]).norm(dim=-1).mean(),
        "gripper": F.binary_cross_entropy_with_logits(prediction[..., 6], target[..., 6]),
        "direction": (direction(prediction[..., :3]) - direction(target[..., :3]))
        .norm(dim=-1)
        .mean(),
    }
    terms["loss"] = (
        terms["translation"] + terms["rotation"] + terms["gripper"] + lambda_d * terms["direction"]
    )
    return terms


def grouped_terms(per_value: torch.Tensor) -> dict[str, torch.Tensor]:
    """A (B, chunk, 7) per-value loss -> its mean ("loss") and the means over translation,
    rotation and gripper values."""
    return {
        "loss": per_value.mean(),
        "translation": per_value[..., :3].mean(),
        "rotation": per_value[..., 3:6].mean(),
        "gripper": per_value[..., GRIPPER].mean(),
    }


def to_unit_range(actions: torch.Tensor) -> torch.Tensor:
    """Normalised (..., 7) targets -> all values in [-1, 1]: the gripper's 0 / 1 as -1 / +1."""
    unit = actions.float().clone()
    unit[..., GRIPPER] = 2 * unit[..., GRIPPER] - 1
    return unit.clamp(-1, 1)


def actions_to_bins(values: torch.Tensor) -> torch.Tensor:
    """Values in [-1, 1] -> bin indices 0..255 (long) of 256 equal bins (1 falls in the last)."""
    bins = torch.floor((values.float().clamp(-1, 1) + 1) / 2 * ACTION_BINS).long()
    return bins.clamp(max=ACTION_BINS - 1)


def bins_to_actions(bins: torch.Tensor) -> torch.Tensor:
    """Bin indices -> their centres in [-1, 1] (float32): within half a bin, 1/256, of any
    value that fell in them."""
    return (bins.float() + 0.5) * (2 / ACTION_BINS) - 1


@dataclass
class ActionPrefix:
    """The language model's input up to and including the action-reading token (the query).

    Attributes:
        embeds: (B, L, D) input embeddings; attention: (B, L) long, 0 on the left padding.
        language_model: the backbone's language model (no head), which also embeds token ids.
    """

    embeds: torch.Tensor
    attention: torch.Tensor
    language_model: nn.Module

    def hidden_states(self, extra: torch.Tensor | None = None) -> torch.Tensor:
        """Last-layer hidden states (B, 1 + N, D) of the query and of N embeddings ``extra``
        (B, N, D) appended after it, in one pass."""
        embeds, attention = self.embeds, self.attention
        if extra is not None:
            embeds = torch.cat([embeds, extra.to(embeds.dtype)], dim=1)
            attention = F.pad(attention, (0, extra.shape[1]), value=1)
        # Left padding: count positions from each sample's first real token.
        positions = (attention.cumsum(dim=1) - 1).clamp(min=0)
        out = self.language_model(
            inputs_embeds=embeds, attention_mask=attention, position_ids=positions
        )
        return out.last_hidden_state[:, self.embeds.shape[1] - 1 :]

    def last_hidden(self) -> torch.Tensor:
        """(B, D): the query's last-layer hidden state."""
        return self.hidden_states()[:, -1]

    def embed(self, ids: torch.Tensor) -> torch.Tensor:
        return self.language_model.get_input_embeddings()(ids)

    def decode(self, steps: int, next_input: Callable[[torch.Tensor], torch.Tensor]) -> None:
        """Greedy-style decoding: ``next_input(hidden (B, D))`` sees the newest token's hidden
        state and returns the (B, D) embedding to append; called ``steps`` times, the prefix
        encoded once and each appended token once (key/value cache)."""
        positions = (self.attention.cumsum(dim=1) - 1).clamp(min=0)
        out = self.language_model(
            inputs_embeds=self.embeds,
            attention_mask=self.attention,
            position_ids=positions,
            use_cache=True,
        )
        attention, position = self.attention, positions[:, -1:]
        for step in range(steps):
            embedding = next_input(out.last_hidden_state[:, -1])
            if step == steps - 1:
                return
            attention = F.pad(attention, (0, 1), value=1)
            position = position + 1
            out = self.language_model(
                inputs_embeds=embedding[:, None].to(self.embeds.dtype),
                attention_mask=attention,
                position_ids=position,
                cache=out.cache,
                use_cache=True,
            )


class ActionHead(abc.ABC):
    """What every head is (module docstring): built from a model's config, it gives the loss of a
    training pass and the actions of an inference pass. A head is also an ``nn.Module``; this
    mixin only states the interface, so a head can keep the layout of its weights (the MLP head
    is an ``nn.Sequential``)."""

    @classmethod
    @abc.abstractmethod
    def build(cls, config, text_dim: int, vocab_size: int) -> ActionHead:
        """The head for ``config`` (a FourDVLAConfig) on a language model of width
        ``text_dim`` whose tokenizer has ``vocab_size`` base tokens."""

    @staticmethod
    @abc.abstractmethod
    def describe(config) -> str:
        """One line for the model card."""

    @abc.abstractmethod
    def loss(self, prefix: ActionPrefix, targets: torch.Tensor):
        """(the pass's prediction or None, the loss terms) for (B, chunk, 7) targets."""

    @abc.abstractmethod
    def predict(self, prefix: ActionPrefix) -> torch.Tensor:
        """(B, chunk, 7) normalised actions, the gripper slot a score (> 0: closed)."""


class MLPHead(nn.Sequential, ActionHead):
    """Linear(D, hidden) - GELU - Linear(hidden, chunk x 7) on the query's hidden state; the
    gripper value is a logit. (A Sequential, so checkpoints keep their ``action_head.0`` and
    ``action_head.2`` weights.)"""

    @classmethod
    def build(cls, config, text_dim: int, vocab_size: int) -> MLPHead:
        return cls(
            text_dim, config.head_hidden, config.chunk, config.lambda_d, config.direction_eps
        )

    @staticmethod
    def describe(config) -> str:
        h = config.head_hidden
        return f"Linear(D, {h}) - GELU - Linear({h}, 7 x chunk) on the action query's hidden state"

    def __init__(self, text_dim: int, hidden: int, chunk: int, lambda_d: float, eps: float):
        super().__init__(
            nn.Linear(text_dim, hidden), nn.GELU(), nn.Linear(hidden, chunk * ACTION_DIM)
        )
        self.chunk, self.lambda_d, self.eps = chunk, lambda_d, eps

    def predict(self, prefix: ActionPrefix) -> torch.Tensor:
        hidden = prefix.last_hidden()
        return self(hidden).view(len(hidden), self.chunk, ACTION_DIM)

    def loss(self, prefix: ActionPrefix, targets: torch.Tensor):
        prediction = self.predict(prefix)
        return prediction, action_loss(prediction, targets, self.lambda_d, self.eps)


class AutoregressiveHead(nn.Module, ActionHead):
    """Actions as tokens, OpenVLA's way (module docstring): teacher forcing, greedy decoding."""

    @classmethod
    def build(cls, config, text_dim: int, vocab_size: int) -> AutoregressiveHead:
        return cls(text_dim, config.chunk, vocab_size)

    @staticmethod
    def describe(config) -> str:
        return "OpenVLA's 256 bins per dimension as tokens, greedy decoding"

    def __init__(self, text_dim: int, chunk: int, vocab_size: int):
        super().__init__()
        if vocab_size < ACTION_BINS:
            raise ValueError(
                f"head: the autoregressive head needs a vocabulary of >= {ACTION_BINS} tokens "
                f"for its bins, the tokenizer has {vocab_size}"
            )
        self.chunk, self.vocab_size = chunk, vocab_size
        self.logits = nn.Linear(text_dim, ACTION_BINS)  # output b: the logit of bin b's token

    def token_ids(self, bins: torch.Tensor) -> torch.Tensor:
        return self.vocab_size - 1 - bins

    def loss(self, prefix: ActionPrefix, targets: torch.Tensor):
        bins = actions_to_bins(to_unit_range(targets)).flatten(1)  # (B, chunk x 7)
        # The query reads the first bin; each bin token, fed back, reads the next.
        hidden = prefix.hidden_states(prefix.embed(self.token_ids(bins[:, :-1])))
        logits = self.logits(hidden).float()
        per_value = F.cross_entropy(logits.flatten(0, 1), bins.flatten(), reduction="none")
        return None, grouped_terms(per_value.view(len(bins), self.chunk, ACTION_DIM))

    def predict(self, prefix: ActionPrefix) -> torch.Tensor:
        picked: list[torch.Tensor] = []

        def next_input(hidden: torch.Tensor) -> torch.Tensor:
            picked.append(self.logits(hidden).argmax(dim=-1))
            return prefix.embed(self.token_ids(picked[-1]))

        prefix.decode(self.chunk * ACTION_DIM, next_input)
        values = bins_to_actions(torch.stack(picked, dim=1))
        return values.view(-1, self.chunk, ACTION_DIM).to(prefix.embeds.dtype)


def timestep_features(t: torch.Tensor, dim: int = TIME_FEATURES) -> torch.Tensor:
    """Sinusoidal features (B, dim) of integer timesteps (B,), periods 2 pi .. 2 pi 10^4 steps."""
    rate = torch.exp(
        torch.arange(dim // 2, dtype=torch.float32, device=t.device) * (-math.log(1e4) / (dim // 2))
    )
    angles = t.float()[:, None] * rate
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class DiffusionHead(nn.Module, ActionHead):
    """A denoiser eps^(x_t, t, h): MLP(x_t, h) plus an MLP embedding of t after the first layer,
    where h is the query's hidden state; DDPM epsilon loss, DDIM sampling (module docstring)."""

    @classmethod
    def build(cls, config, text_dim: int, vocab_size: int) -> DiffusionHead:
        return cls(
            text_dim,
            config.head_hidden,
            config.chunk,
            config.diffusion_steps,
            config.diffusion_inference_steps,
        )

    @staticmethod
    def describe(config) -> str:
        return "a conditional MLP denoiser, DDPM training, DDIM sampling"

    def __init__(self, text_dim: int, hidden: int, chunk: int, steps: int, inference_steps: int):
        super().__init__()
        self.chunk, self.inference_steps = chunk, inference_steps
        self.schedule = DDIMSchedule(steps)
        size = chunk * ACTION_DIM
        self.time_embedding = nn.Sequential(
            nn.Linear(TIME_FEATURES, hidden), nn.SiLU(), nn.Linear(hidden, hidden)
        )
        self.input = nn.Linear(size + text_dim, hidden)
        self.output = nn.Sequential(
            nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, size)
        )

    def denoise(self, x: torch.Tensor, t: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        """eps^ (B, chunk x 7) for noisy chunks x (B, chunk x 7) at timesteps t (B,)."""
        dtype = self.input.weight.dtype
        time = self.time_embedding(timestep_features(t).to(dtype))
        return self.output(self.input(torch.cat([x.to(dtype), condition.to(dtype)], -1)) + time)

    def loss(self, prefix: ActionPrefix, targets: torch.Tensor):
        condition = prefix.last_hidden()
        x0 = to_unit_range(targets).flatten(1)
        noise = torch.randn_like(x0)
        t = torch.randint(0, self.schedule.steps, (len(x0),), device=x0.device)
        eps = self.denoise(self.schedule.add_noise(x0, noise, t), t, condition).float()
        per_value = (eps - noise).square().view(len(x0), self.chunk, ACTION_DIM)
        return None, grouped_terms(per_value)

    def predict(self, prefix: ActionPrefix) -> torch.Tensor:
        condition = prefix.last_hidden()
        noise = torch.randn(len(condition), self.chunk * ACTION_DIM).to(condition.device)
        x0 = self.schedule.sample(
            lambda x, t: self.denoise(x, t, condition), noise, self.inference_steps
        )
        return x0.view(-1, self.chunk, ACTION_DIM).to(condition.dtype)


# The heads by ``FourDVLAConfig.head`` name (the config checks names against its own torch-free
# list, configuration.HEADS, which a test keeps equal to these keys).
HEADS: dict[str, type[ActionHead]] = {
    "mlp": MLPHead,
    "autoregressive": AutoregressiveHead,
    "diffusion": DiffusionHead,
}


def build_action_head(config, text_dim: int, vocab_size: int) -> ActionHead:
    """The head ``config.head`` names (a FourDVLAConfig), for a language model of width
    ``text_dim`` whose tokenizer has ``vocab_size`` base tokens."""
    return HEADS[config.head].build(config, text_dim, vocab_size)
