"""Helpers shared by the model and policy tests."""

import torch

from fourdvla.model import FourDVLA, Sample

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
