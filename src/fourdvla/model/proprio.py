"""The proprioceptive token (``FourDVLAConfig.proprio``, the appendix's "Prop." ablation).

The observation's ``state`` (D,) in its own units (LIBERO: end-effector position in metres and
extrinsic xyz Euler angles in radians in the robot base frame, then the two finger joints in
metres; DROID: the end-effector pose and the gripper) is standardised per dimension and embedded
by a two-layer MLP into one token, which the model places right before the action query.

The standardisation keeps running statistics of the states seen in training (count, mean,
variance, merged batch by batch with Chan et al.'s parallel update; frozen in eval mode), as
observation normalisers in reinforcement learning do (VecNormalize). They live in the model's
buffers, so they travel with every checkpoint and need no statistics file, and any data source
the trainer reads (an episode store or shards) feeds them. Before any training step they are
the identity (mean 0, variance 1).
"""

from __future__ import annotations

import torch
import torch.nn as nn

MIN_STD = 1e-3  # in the state's units: a constant dimension would otherwise blow up noise
CLIP = 5.0  # standardised values beyond +-5 (a state far outside training) are clipped


class ProprioEmbedding(nn.Module):
    """(B, D) states -> (B, out_dim) tokens: running standardisation, then an MLP."""

    def __init__(self, state_dim: int, out_dim: int):
        super().__init__()
        self.state_dim = state_dim
        self.register_buffer("count", torch.zeros((), dtype=torch.long))
        self.register_buffer("mean", torch.zeros(state_dim))
        self.register_buffer("var", torch.ones(state_dim))
        self.mlp = nn.Sequential(
            nn.Linear(state_dim, out_dim), nn.GELU(), nn.Linear(out_dim, out_dim)
        )

    @torch.no_grad()
    def update(self, states: torch.Tensor) -> None:
        """Merge a batch (B, D) into the running count, mean and (population) variance."""
        n, m = self.count.item(), len(states)
        batch_mean, batch_var = states.mean(0), states.var(0, unbiased=False)
        total = n + m
        delta = batch_mean - self.mean.float()
        mean = self.mean.float() + delta * (m / total)
        var = (self.var.float() * n + batch_var * m + delta.square() * (n * m / total)) / total
        self.mean.copy_(mean)
        self.var.copy_(var)
        self.count.fill_(total)

    def standardise(self, states: torch.Tensor) -> torch.Tensor:
        std = self.var.float().sqrt().clamp(min=MIN_STD)
        return ((states - self.mean.float()) / std).clamp(-CLIP, CLIP)

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        if states.dim() != 2 or states.shape[1] != self.state_dim:
            raise ValueError(
                f"state: expected (batch, {self.state_dim}) (proprio_dim), got "
                f"{tuple(states.shape)}"
            )
        states = states.float()
        if self.training:
            self.update(states)
        return self.mlp(self.standardise(states).to(self.mlp[0].weight.dtype))
