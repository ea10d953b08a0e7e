"""No NaN reaches a robot: geometry that would overflow float32 where the model lifts it to points
is refused, in process and by the server, and leaves no frame in the history; every action is
checked before it is returned, so a model that predicts NaN answers an error, never an action."""

import re

import numpy as np
import pytest
import torch
from helpers import small_model
from served import Served, actions

from fourdvla.client import PolicyClient
from fourdvla.observation import validate_observation
from fourdvla.policy import FourDVLAPolicy, NonFiniteAction
from fourdvla.serve import wire


def _depth(camera):
    return {**camera, "depth": np.full_like(camera["depth"], 3e38)}


def _translation(value):
    def move(camera):
        pose = camera["cam_to_base"].copy()
        pose[:3, 3] = value
        return {**camera, "cam_to_base": pose}

    return move


def _focal(camera):
    K = camera["K"].copy()
    K[0, 0] = K[1, 1] = 1e-300
    return {**camera, "K": K}


# Each made a step answer [nan, nan, nan, nan, nan, nan, 0] and stayed in the history.
TRIGGERS = {
    "depth 3e38": (_depth, r"\['depth'\]: values beyond 1000 m"),
    "translation 3e38": (_translation(3e38), r"\['cam_to_base'\]: translation of 3e\+38 m"),
    "translation 1e300": (_translation(1e300), r"\['cam_to_base'\]: translation of 1e\+300 m"),
    "fx = fy = 1e-300": (_focal, r"\['K'\]: focal lengths fx, fy must be within"),
}


def hostile(observation: dict, trigger: str) -> dict:
    change = TRIGGERS[trigger][0]
    return {**observation, "cameras": {"agentview": change(observation["cameras"]["agentview"])}}


@pytest.fixture(scope="module")
def model():
    return small_model(views=("agentview",), window=5, num_frames=3)


@pytest.fixture(scope="module")
def stream(episode):
    return [
        {"instruction": o["instruction"], "cameras": {"agentview": o["cameras"]["agentview"]}}
        for o in episode[:6]
    ]


@pytest.fixture(scope="module")
def expected(model, stream):
    policy = FourDVLAPolicy(model)
    return [policy.step(o) for o in stream]


@pytest.mark.parametrize("trigger", TRIGGERS)
def test_out_of_range_geometry_is_refused_and_leaves_no_frame(model, stream, expected, trigger):
    policy = FourDVLAPolicy(model)
    np.testing.assert_allclose(policy.step(stream[0]), expected[0], atol=1e-5)
    with pytest.raises(ValueError, match=TRIGGERS[trigger][1]):
        policy.step(hostile(stream[1], trigger))
    with pytest.raises(ValueError, match=TRIGGERS[trigger][1]):
        policy.observe(hostile(stream[1], trigger))
    # The episode goes on as if the refused frames never came: every later action is the clean
    # episode's (and so finite).
    for t in range(1, len(stream)):
        np.testing.assert_allclose(policy.step(stream[t]), expected[t], atol=1e-5)


def test_points_are_checked_in_float32_where_the_model_lifts_them(model, stream):
    """The contract's ranges keep the points finite; the processor checks them again in the
    dtype it hands them on in, for any caller that skips the contract."""
    camera = _depth(stream[0]["cameras"]["agentview"])  # not validated: straight to the model
    with pytest.raises(ValueError, match="overflows float32"):
        model.processor.view(camera, model.config.current_size)


def test_a_state_finite_only_in_float64_is_refused():
    observation = {
        "instruction": "pick",
        "cameras": {
            "agentview": {
                "rgb": np.zeros((8, 8, 3), np.uint8),
                "depth": np.ones((8, 8), np.float32),
                "K": np.array([[8.0, 0, 4], [0, 8, 4], [0, 0, 1]]),
                "cam_to_base": np.eye(4),
            }
        },
        "state": np.array([0.1, 1e300]),
    }
    with pytest.raises(ValueError, match=r"state: must be finite \(in float32"):
        validate_observation(observation)


def test_the_server_refuses_out_of_range_geometry_and_the_session_goes_on(model, stream, expected):
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    with Served(model) as served:
        session = served.session()
        np.testing.assert_allclose(
            actions(served.act(stream[0], session_id=session)), expected[0], atol=1e-5
        )
        for trigger, (_, message) in TRIGGERS.items():
            for extra in ({}, {"observe": True}):
                reply = served.act(hostile(stream[1], trigger), session_id=session, **extra)
                assert reply.status_code == 400, (trigger, reply.text)
                assert re.search(message, reply.json()["error"]), reply.text
            with connect(served.uri) as ws:
                ws.recv()
                ws.send(wire.pack(hostile(stream[1], trigger)))
                assert re.search(message, ws.recv(timeout=30))
                with pytest.raises(ConnectionClosed) as closed:
                    ws.recv(timeout=30)
                assert closed.value.rcvd.code == 1003
        for t in range(1, 4):  # nothing of the refused frames was kept
            np.testing.assert_allclose(
                actions(served.act(stream[t], session_id=session)), expected[t], atol=1e-5
            )


@pytest.fixture()
def diverged():
    """A real model whose action query went NaN (a diverged fine-tune, a bad checkpoint)."""
    model = small_model(views=("agentview",), window=5, num_frames=3)
    with torch.no_grad():
        model.action_query.fill_(float("nan"))
    return model


def mend(model) -> None:
    """Any finite query again; whatever the episode kept shows in the next actions."""
    with torch.no_grad():
        model.action_query.normal_(0, 0.02)


def test_a_non_finite_action_is_an_error_never_an_action(diverged, stream):
    model = diverged
    policy = FourDVLAPolicy(model)
    with pytest.raises(NonFiniteAction, match="non-finite action"):
        policy.step(stream[0])
    with pytest.raises(NonFiniteAction):
        policy.act(stream[0])
    assert policy._timestep == 0 and not policy._frames and not policy._queue
    mend(model)
    first = FourDVLAPolicy(model).step(stream[0])
    np.testing.assert_allclose(policy.step(stream[0]), first, atol=1e-5)


def test_the_server_answers_a_non_finite_action_with_an_error(diverged, stream, caplog):
    model = diverged
    with Served(model) as served, caplog.at_level("ERROR", logger="fourdvla.serve.server"):
        session = served.session()
        reply = served.act(stream[0], session_id=session)
        assert reply.status_code == 500, reply.text
        assert reply.json()["error"].startswith("NonFiniteAction: the model predicted")
        assert "a step was refused: the model predicted a non-finite action" in caplog.text
        with PolicyClient(port=served.config.port, timeout=30) as client:
            with pytest.raises(RuntimeError, match="NonFiniteAction"):
                client.infer(stream[0])
        mend(model)
        # The refused step left no frame: the session's next step is its episode's first.
        first = FourDVLAPolicy(model).step(stream[0])
        np.testing.assert_allclose(
            actions(served.act(stream[0], session_id=session)), first, atol=1e-5
        )
