"""Helpers the tests share: small models, samples and episodes, the training command line."""

import os
import sys

import numpy as np
import torch

from fourdvla.data.episode import Episode
from fourdvla.model import FourDVLA, Sample
from fourdvla.synthetic import synthetic_episode

SMALL = {"current_size": (112, 112), "history_size": (56, 56), "window": 6, "num_frames": 3}


def small_model(**overrides) -> FourDVLA:
    """The tiny preset at small resolutions, so a forward pass takes milliseconds."""
    return FourDVLA.from_preset("tiny", **{**SMALL, **overrides})


def randomise_spatial_embedding(model: FourDVLA, seed: int = 0) -> None:
    """The embedding's last layer starts at zero (a no-op); give it weights so depth matters."""
    generator = torch.Generator().manual_seed(seed)
    last = model.spatial_embedding.mlp[-1]
    with torch.no_grad():
        last.weight.copy_(torch.randn(last.weight.shape, generator=generator) * 0.5)
        last.bias.copy_(torch.randn(last.bias.shape, generator=generator) * 0.5)


def make_sample(model: FourDVLA, episode, t: int, offsets: list[int], actions=None) -> Sample:
    """A sample for frame t with history frames t - j for j in ``offsets`` (pixels, not cached)."""
    proc, cfg = model.processor, model.config
    obs = episode[t]
    current = [proc.view(obs["cameras"][name], cfg.current_size) for name in cfg.views]
    history = [
        proc.view(episode[t - j]["cameras"][cfg.views[0]], cfg.history_size) for j in offsets
    ]
    return Sample(
        input_ids=proc.prompt_ids(obs["instruction"], len(offsets)),
        current=current,
        history=history,
        history_offsets=list(offsets),
        timestep=t,
        actions=actions,
    )


def make_episode(steps=10, size=(48, 64), seed=0, views=("agentview", "wrist")) -> Episode:
    observations = synthetic_episode(steps=steps, size=size, views=views)
    rng = np.random.default_rng(seed)
    cameras = {
        name: {
            key: np.stack([o["cameras"][name][key] for o in observations])
            for key in ("rgb", "depth", "K", "cam_to_base")
        }
        for name in views
    }
    cameras[views[0]]["depth"][:, 0, :5] = 0.0  # some missing depth
    actions = rng.normal(0, 0.05, (steps, 7)).astype(np.float32)
    actions[:, 6] = rng.integers(0, 2, steps)
    return Episode(
        instruction=observations[0]["instruction"],
        actions=actions,
        cameras=cameras,
        timestamps=np.arange(steps) / 15.0,
        proprio=np.stack([o["state"] for o in observations]),
        metadata={"source": "synthetic", "robot": "none", "seed": seed},
        extras={"note": np.bytes_("hello")},
    )


# A recipe's fields for a training run of seconds.
FAST = [
    "batch_size=8",
    "num_workers=0",
    "checkpoint_every=3",
    "log_every=1",
    "model.views=agentview",
]


def chunked_checkpoint(path) -> FourDVLA:
    """A model predicting chunks of 3 with history, saved at ``path``: executing its chunks
    exercises ``observe`` as well as ``act``."""
    model = small_model(views=("agentview",), chunk=3)
    randomise_spatial_embedding(model)
    model.save_pretrained(path)
    return model


class Logged:
    """A policy that keeps the actions it returns."""

    def __init__(self, policy):
        self.policy, self.actions = policy, []

    def reset(self):
        self.policy.reset()

    def wants_observation(self):
        return self.policy.wants_observation()

    def act(self, observation):
        self.actions.append(self.policy.act(observation))
        return self.actions[-1]


def cli(*args, torchrun=False):
    prefix = [sys.executable, "-m", "fourdvla.cli"]
    if torchrun:
        prefix = [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc_per_node",
            "2",
            "--master_port",
            str(29600 + os.getpid() % 300),
            "-m",
            "fourdvla.cli",
        ]
    return [*prefix, *args]
