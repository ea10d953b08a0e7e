"""Chunk execution in the policy (``FourDVLAPolicy.act``): the open-loop action queue the
evaluation loop used to keep itself."""

import numpy as np
import pytest
from helpers import small_model

from fourdvla.policy import FourDVLAPolicy

VIEWS = ("agentview", "wrist")


def plan_list_actions(policy, episode, execute):
    """The loop ``act`` replaces: a list of planned actions, ``observe`` while it lasts."""
    planned, out = [], []
    for obs in episode:
        if planned:
            policy.observe(obs)
        else:
            actions = policy.step(obs)
            planned = list(actions[:execute] if actions.ndim == 2 else [actions])
        out.append(planned.pop(0))
    return out


@pytest.mark.parametrize(("chunk", "execute"), [(3, 2), (3, 3), (3, 1), (1, 1)])
def test_act_gives_the_plan_list_loops_actions(episode, chunk, execute):
    model = small_model(views=VIEWS, chunk=chunk)
    policy = FourDVLAPolicy(model, execute=execute)
    acted = [policy.act(obs) for obs in episode]
    expected = plan_list_actions(FourDVLAPolicy(model), episode, execute)
    assert all(a.shape == (7,) for a in acted)
    np.testing.assert_array_equal(np.stack(acted), np.stack(expected))
    # Predictions (and so their history offsets) happen every ``execute`` steps only.
    probe = FourDVLAPolicy(model, execute=execute)
    predicted = []
    for obs in episode:
        before = probe.last_offsets
        probe.act(obs)
        predicted.append(probe.last_offsets is not before)
    assert predicted == [t % execute == 0 for t in range(len(episode))]


def test_reset_forgets_the_queued_actions(episode):
    model = small_model(views=VIEWS, chunk=3)
    policy = FourDVLAPolicy(model, execute=3)
    policy.act(episode[0])  # two actions of this chunk still queued
    policy.reset()
    fresh = FourDVLAPolicy(model, execute=3)
    np.testing.assert_array_equal(policy.act(episode[5]), fresh.act(episode[5]))


def test_execute_beyond_the_chunk_is_refused():
    with pytest.raises(ValueError, match=r"execute: 4 must be in 1\.\.3"):
        FourDVLAPolicy(small_model(views=VIEWS, chunk=3), execute=4)
    with pytest.raises(ValueError, match=r"execute: 0 must be in 1\.\.1"):
        FourDVLAPolicy(small_model(views=VIEWS), execute=0)
