"""Two arms of one seed start from the same weights in everything they share: a part one arm
has and the other lacks (the spatial embedding, a temporal table, the proprioceptive token, a
history compressor) draws its init apart, so it shifts no other part's."""

import torch

from fourdvla.experiments.common import Recording, Training
from fourdvla.experiments.history import ARMS, HistoryProtocol
from fourdvla.model import FourDVLA
from fourdvla.train.trainer import build_model


def shared_parameters_equal(a: torch.nn.Module, b: torch.nn.Module) -> list[str]:
    """The names both models have with the same shape; asserts there are some and returns those
    whose values differ."""
    sa, sb = a.state_dict(), b.state_dict()
    shared = [k for k in sa if k in sb and sa[k].shape == sb[k].shape]
    assert len(shared) > 50
    return [k for k in shared if not torch.equal(sa[k], sb[k])]


def test_the_rgb_and_3d_arms_of_a_seed_share_their_initial_weights():
    training, recording = Training(), Recording()
    for seed in (0, 3):
        rgb = build_model(training.recipe(recording, "rgb", seed))
        spatial = build_model(training.recipe(recording, "3d", seed))
        assert rgb.spatial_embedding is None and spatial.spatial_embedding is not None
        assert shared_parameters_equal(rgb, spatial) == []
    # The seed still decides the init: another seed gives other weights everywhere.
    other = build_model(training.recipe(recording, "3d", 1))
    assert "action_query" in shared_parameters_equal(spatial, other)
    assert not torch.equal(
        other.spatial_embedding.mlp[0].weight, spatial.spatial_embedding.mlp[0].weight
    )


def test_the_history_arms_share_the_base_arm_initial_weights():
    protocol = HistoryProtocol()
    base = build_model(protocol.recipe(next(a for a in ARMS if a.name == "mbs"), 0))
    for name in ("proprio", "no_temporal", "qformer", "single", "additive"):
        arm = next(a for a in ARMS if a.name == name)
        assert shared_parameters_equal(base, build_model(protocol.recipe(arm, 0))) == [], name


def test_building_a_model_draws_nothing_from_the_global_generator_for_its_4d_parts():
    torch.manual_seed(7)
    FourDVLA.from_preset("tiny", seed=None, spatial=True, proprio=True)
    after_full = torch.rand(3)
    torch.manual_seed(7)
    FourDVLA.from_preset("tiny", seed=None, spatial=False, temporal="none")
    assert torch.equal(torch.rand(3), after_full)  # what training draws next is the same
