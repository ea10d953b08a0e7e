"""Peer clients, unmodified: openpi's WebsocketClientPolicy speaking its LIBERO harness's keys,
and OpenVLA's deploy.py convention (json-numpy over HTTP), against ``fourdvla serve``'s adapters,
giving the in-process policy's actions on the same inputs."""

import json

import httpx
import json_numpy
import numpy as np
import pytest
from helpers import randomise_spatial_embedding, small_model
from openpi_client import image_tools
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from scipy.spatial.transform import Rotation
from served import Served

from fourdvla.calibration import parse_calibration
from fourdvla.geometry import resize_depth, resize_intrinsics
from fourdvla.policy import FourDVLAPolicy
from fourdvla.serve.adapters import make_adapter
from fourdvla.synthetic import synthetic_episode

BASE_IN_WORLD = np.array([-0.66, 0.0, 0.912])  # LIBERO's robot0_base in the simulator's world
EE_ROTATION = Rotation.from_euler("xyz", [np.pi, 0.0, 0.3])
SIZE = 224  # the harness's resize_size


def ee_pose(observation) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = EE_ROTATION.as_matrix(), observation["state"]
    return pose


@pytest.fixture(scope="module")
def libero_like():
    """A synthetic cell rendered as LIBERO renders (256 x 256, upright: the project's view)."""
    return synthetic_episode(steps=40, size=(256, 256))


def cell(first, views, world: bool) -> dict:
    world_to_base = np.eye(4)
    world_to_base[:3, 3] = -BASE_IN_WORLD
    data = {"cameras": {}}
    for view in views:
        camera = first["cameras"][view]
        entry = {"image_size": [256, 256], "K": camera["K"].tolist()}
        if view == "wrist":
            entry["cam_to_ee"] = (np.linalg.inv(ee_pose(first)) @ camera["cam_to_base"]).tolist()
        else:
            entry["cam_to_base"] = camera["cam_to_base"].tolist()
        data["cameras"][view] = entry
    if world:
        data["end_effector"] = {"state_to_base": world_to_base.tolist()}
    return data


def harness_element(observation, prompt=None) -> dict:
    """What openpi's examples/libero/main.py sends: robosuite's bottom-up render turned by 180
    degrees, resize_with_pad to 224, the world-frame state with axis-angle, and the prompt."""
    images = []
    for view in ("agentview", "wrist"):
        robosuite = observation["cameras"][view]["rgb"][::-1]  # MuJoCo's bottom-up image
        img = np.ascontiguousarray(robosuite[::-1, ::-1])
        images.append(image_tools.convert_to_uint8(image_tools.resize_with_pad(img, SIZE, SIZE)))
    state = np.concatenate(
        [observation["state"] + BASE_IN_WORLD, EE_ROTATION.as_rotvec(), [0.039, -0.039]]
    )
    return {
        "observation/image": images[0],
        "observation/wrist_image": images[1],
        "observation/state": state,
        "prompt": prompt or observation["instruction"],
    }


def contract(observation, instruction=None) -> dict:
    """The same inputs in the project's contract, computed from the upright images: resized
    with openpi's own resize (224 x 224 from 256 x 256: no padding), K scaled, no depth (the
    harness sends none), the cameras' true poses."""
    cameras = {}
    for view, camera in observation["cameras"].items():
        rgb = image_tools.resize_with_pad(camera["rgb"], SIZE, SIZE)
        cameras[view] = {
            "rgb": rgb,
            "depth": np.zeros(rgb.shape[:2], np.float32),
            "K": resize_intrinsics(camera["K"], (256, 256), (SIZE, SIZE)),
            "cam_to_base": camera["cam_to_base"],
        }
    return {"instruction": instruction or observation["instruction"], "cameras": cameras}


def libero_actions(chunk: np.ndarray) -> np.ndarray:
    """The project's actions in LIBERO's convention: in LIBERO the base has the world's
    orientation (the deltas stay), the gripper 0 / 1 becomes -1 / +1."""
    out = chunk.astype(np.float64).copy()
    out[:, 6] = np.where(chunk[:, 6] > 0.5, 1.0, -1.0)
    return out


@pytest.fixture(scope="module")
def two_view_model():
    model = small_model(views=("agentview", "wrist"), window=5, num_frames=3, chunk=5)
    randomise_spatial_embedding(model)
    return model


def test_openpi_libero_harness_unmodified(two_view_model, libero_like):
    model = two_view_model
    calibration = parse_calibration(cell(libero_like[0], model.config.views, world=True))
    adapter = make_adapter("openpi-libero", model, calibration)
    # The premise of mirroring back: openpi's resize commutes with the mirror, exactly.
    first = libero_like[0]["cameras"]["agentview"]["rgb"]
    np.testing.assert_array_equal(
        harness_element(libero_like[0])["observation/image"][:, ::-1],
        image_tools.resize_with_pad(first, SIZE, SIZE),
    )
    with Served(model, adapter=adapter) as served:
        client = WebsocketClientPolicy(host="127.0.0.1", port=served.config.port)  # no reset, ever
        assert client.get_server_metadata()["action_shape"] == [5, 7]
        reference = FourDVLAPolicy(model)
        # One episode (the hand moves 1.1 cm between requests), then the harness's next episode
        # on the same connection: the scene reset, the hand back at its start (35 cm away).
        sequence = [(30, None), (31, None), (32, None), (0, "reset"), (1, None)]
        for index, expect in sequence:
            if expect == "reset":
                continued = FourDVLAPolicy(model)  # what a leaked history would give
                for i in (30, 31, 32, 0):
                    leaked = continued.step(contract(libero_like[i]))
                reference.reset()
            chunk = client.infer(harness_element(libero_like[index]))["actions"]
            assert len(chunk) >= 5  # the harness's own assert
            expected = libero_actions(reference.step(contract(libero_like[index])))
            np.testing.assert_allclose(chunk, expected, atol=1e-5)
            if expect == "reset":
                assert np.abs(chunk - libero_actions(leaked)).max() > 1e-4
        # A new prompt is a new task: a new episode too.
        chunk = client.infer(harness_element(libero_like[2], prompt="open the drawer"))["actions"]
        reference.reset()
        expected = reference.step(contract(libero_like[2], instruction="open the drawer"))
        np.testing.assert_allclose(chunk, libero_actions(expected), atol=1e-5)
        # {"reset": True} is the exact way.
        assert client.infer({"reset": True}) == {"reset": True}
        reference.reset()
        chunk = client.infer(harness_element(libero_like[3], prompt="open the drawer"))["actions"]
        expected = reference.step(contract(libero_like[3], instruction="open the drawer"))
        np.testing.assert_allclose(chunk, libero_actions(expected), atol=1e-5)
        # The reply names the missing depth; given depth in the extra keys, it is used.
        element = harness_element(libero_like[4], prompt="open the drawer")
        assert client.infer(element)["missing_depth"] == ["agentview", "wrist"]
        robosuite_depth = libero_like[5]["cameras"]["agentview"]["depth"][::-1]
        sent = resize_depth(np.ascontiguousarray(robosuite_depth[::-1, ::-1]), (SIZE, SIZE))
        element = harness_element(libero_like[5], prompt="open the drawer")
        element["observation/image_depth"] = sent
        reply = client.infer(element)
        reference.step(contract(libero_like[4], instruction="open the drawer"))
        with_depth = contract(libero_like[5], instruction="open the drawer")
        with_depth["cameras"]["agentview"]["depth"] = sent[:, ::-1]  # laid out as its image
        np.testing.assert_allclose(
            reply["actions"], libero_actions(reference.step(with_depth)), atol=1e-5
        )
        assert reply["missing_depth"] == ["wrist"]


def test_openpi_libero_refuses_what_it_cannot_serve(two_view_model, libero_like):
    with pytest.raises(ValueError, match=r"--cameras must calibrate every view .*\['wrist'\]"):
        make_adapter(
            "openpi-libero",
            two_view_model,
            parse_calibration(cell(libero_like[0], ("agentview",), world=True)),
        )
    proprio = small_model(views=("agentview",), proprio=True)
    with pytest.raises(ValueError, match="reads the proprioceptive state"):
        make_adapter(
            "openpi-libero", proprio, parse_calibration(cell(libero_like[0], ("agentview",), True))
        )


@pytest.fixture(scope="module")
def one_view_model():
    model = small_model(views=("agentview",), window=5, num_frames=3)
    randomise_spatial_embedding(model)
    return model


def test_openvla_deploy_client_unmodified(one_view_model, episode):
    model = one_view_model
    first = episode[0]["cameras"]["agentview"]
    height, width = first["rgb"].shape[:2]
    calibration = parse_calibration(
        {
            "cameras": {
                "agentview": {
                    "image_size": [height, width],
                    "K": first["K"].tolist(),
                    "cam_to_base": first["cam_to_base"].tolist(),
                }
            }
        }
    )

    def seen(observation) -> dict:  # the contract inputs the server should build
        camera = observation["cameras"]["agentview"]
        return {
            "instruction": observation["instruction"],
            "cameras": {"agentview": {**camera, "depth": np.zeros((height, width), np.float32)}},
        }

    with Served(model, adapter=make_adapter("openvla", model, calibration)) as served:
        url = served.url + "/act"
        # OpenVLA's deploy client: requests.post(url, json={...}) with json_numpy.patch(),
        # i.e. a json-numpy body; the reply is the bare action array.
        for obs in episode[:2]:
            payload = {
                "image": obs["cameras"]["agentview"]["rgb"],
                "instruction": obs["instruction"],
                "unnorm_key": "libero_spatial_no_noops",
            }
            reply = httpx.post(url, content=json_numpy.dumps(payload), timeout=60)
            assert reply.status_code == 200, reply.text
            action = json_numpy.loads(reply.text)
            assert isinstance(action, np.ndarray) and action.shape == (7,)
            # No session: each request is an episode of its own, as OpenVLA's server is.
            np.testing.assert_allclose(action, FourDVLAPolicy(model).step(seen(obs)), atol=1e-5)
        # The "encoded" form: the payload as a json-numpy string, the reply one too.
        encoded = {"encoded": json_numpy.dumps(payload)}
        reply = httpx.post(url, content=json.dumps(encoded), timeout=60)
        action = json_numpy.loads(reply.json())
        np.testing.assert_allclose(action, FourDVLAPolicy(model).step(seen(obs)), atol=1e-5)
        # One key more than OpenVLA's, session_id, keeps a history across requests.
        session = httpx.post(served.url + "/sessions").json()["session_id"]
        reference = FourDVLAPolicy(model)
        for obs in episode[:3]:
            payload = {
                "image": obs["cameras"]["agentview"]["rgb"],
                "instruction": obs["instruction"],
            }
            body = json_numpy.dumps({**payload, "session_id": session})
            action = json_numpy.loads(httpx.post(url, content=body, timeout=60).text)
            np.testing.assert_allclose(action, reference.step(seen(obs)), atol=1e-5)
        bad = httpx.post(url, content=json_numpy.dumps({**payload, "proprio": np.zeros(7)}))
        assert bad.status_code == 400 and "proprio: not a key of OpenVLA's /act" in bad.text
        bad = httpx.post(url, content=json.dumps({"encoded": "{}", "image": 1}))
        assert bad.status_code == 400 and "encoded: must be the only key" in bad.text


def test_openvla_needs_one_calibrated_view(two_view_model, one_view_model):
    with pytest.raises(ValueError, match="OpenVLA's clients send one image"):
        make_adapter("openvla", two_view_model)
    with pytest.raises(ValueError, match="--cameras must calibrate 'agentview'"):
        make_adapter("openvla", one_view_model)


def test_serve_records_every_session_into_an_episode_store(episode, tmp_path, capsys):
    from fourdvla.cli import main
    from fourdvla.client import PolicyClient
    from fourdvla.data.store import EpisodeStore
    from fourdvla.serve.record import Recorder

    model = small_model(views=("agentview",), window=5, num_frames=3, chunk=2)
    stream = [
        {"instruction": o["instruction"], "cameras": {"agentview": o["cameras"]["agentview"]}}
        for o in episode[:6]
    ]
    recorder = Recorder(tmp_path / "rec", max_bytes=1 << 30, about={"adapter": "native"})
    with Served(model, adapter=make_adapter("native", model), recorder=recorder) as served:
        with PolicyClient(port=served.config.port, timeout=60) as client:
            first = client.infer(stream[0])["actions"]
            client.observe(stream[1])  # executing the chunk's second action
            third = client.infer(stream[2])["actions"]
            client.reset()
            fourth = client.infer(stream[3])["actions"]
        session = httpx.post(served.url + "/sessions").json()["session_id"]
        replies = []
        for obs in stream[4:6]:
            body = json_numpy.dumps({**obs, "session_id": session})
            replies.append(json_numpy.loads(httpx.post(served.url + "/act", content=body).text))
        anonymous = httpx.post(served.url + "/act", content=json_numpy.dumps(stream[0]))
        assert anonymous.status_code == 200  # served, not recorded: no session
    store = EpisodeStore(tmp_path / "rec")
    episodes = {}
    for name in store.names():
        with store.open(name) as reader:
            episodes[(reader.metadata["connection"], reader.metadata["ended_by"])] = reader.load()
    assert sorted(episodes) == [
        ("http", "server stopped"),
        ("websocket", "closed"),
        ("websocket", "reset"),
    ]
    ws = episodes[("websocket", "reset")]
    assert len(ws) == 3 and ws.metadata["adapter"] == "native"
    # The action after each frame: the step's first, then the chunk's next for the observed one.
    np.testing.assert_allclose(ws.actions, np.stack([first[0], first[1], third[0]]), atol=1e-6)
    np.testing.assert_array_equal(ws.extras["replied"], [True, False, True])
    np.testing.assert_allclose(ws.extras["reply_actions"][2], third, atol=1e-6)
    for t, obs in enumerate(stream[:3]):
        sent = obs["cameras"]["agentview"]
        np.testing.assert_array_equal(ws.cameras["agentview"]["rgb"][t], sent["rgb"])
        np.testing.assert_allclose(ws.cameras["agentview"]["depth"][t], sent["depth"], atol=5e-4)
        np.testing.assert_allclose(ws.cameras["agentview"]["cam_to_base"][t], sent["cam_to_base"])
    assert ws.instruction == stream[0]["instruction"] and np.all(np.diff(ws.timestamps) > 0)
    np.testing.assert_allclose(episodes[("websocket", "closed")].actions, fourth[:1], atol=1e-6)
    http = episodes[("http", "server stopped")]
    np.testing.assert_allclose(
        http.actions, np.stack([r["actions"][0] for r in replies]), atol=1e-6
    )
    assert main(["data", "info", str(tmp_path / "rec")]) == 0
    assert "3 episodes, 6 steps" in capsys.readouterr().out


def test_recording_is_bounded(episode, tmp_path):
    from fourdvla.data.store import EpisodeStore
    from fourdvla.serve.record import Recorder

    obs = {"instruction": "pick", "cameras": {"agentview": episode[0]["cameras"]["agentview"]}}
    actions = np.zeros((1, 7), np.float32)
    # Episodes are cut at max_steps frames (what a session holds in memory).
    recorder = Recorder(tmp_path / "steps", max_bytes=1 << 30, max_steps=2)
    recording = recorder.recording("websocket", ("agentview",))
    for t in range(5):
        recording.add(obs, actions, float(t))
    recorder.close()
    store = EpisodeStore(tmp_path / "steps")
    assert sorted(store.index[n]["steps"] for n in store.names()) == [1, 2, 2]
    # Once the store holds max_bytes, nothing more is written.
    recorder = Recorder(tmp_path / "bytes", max_bytes=1)
    for _ in range(3):
        recording = recorder.recording("http", ("agentview",))
        recording.add(obs, actions, 0.0)
        recording.cut("closed")
    recorder.close()
    assert len(EpisodeStore(tmp_path / "bytes")) == 1


@pytest.mark.slow
def test_libero_calibration_for_the_harness_matches_the_simulator():
    """``fourdvla calib libero``'s file and the adapter, on the real harness inputs: robosuite's
    state observables and the turned render. The wrist pose and K the adapter builds equal the
    simulator's own at every step of a moving, turning hand, and the image is the upright one."""
    pytest.importorskip("libero.libero", reason="needs the sim extra")
    from fourdvla.calibration_check import libero_cell
    from fourdvla.sim.env import LiberoEnv

    views = ("agentview", "robot0_eye_in_hand")
    model = small_model(views=views, chunk=5)
    adapter = make_adapter(
        "openpi-libero", model, parse_calibration(libero_cell("libero_spatial", 0, 128))
    )
    env = LiberoEnv("libero_spatial", 0, views, height=128, width=128, hard_reset=False)
    try:
        env.reset(3, seed=0)
        for _ in range(4):
            truth = {v: env.camera(v) for v in views}
            raw = env.raw._get_observations(force_update=True)  # what the harness reads
            quat = raw["robot0_eef_quat"]
            element = {
                "prompt": env.instruction,
                "observation/state": np.concatenate(
                    [
                        raw["robot0_eef_pos"],
                        Rotation.from_quat(quat).as_rotvec(),
                        raw["robot0_gripper_qpos"],
                    ]
                ),
            }
            for key, view in zip(
                ("observation/image", "observation/wrist_image"), views, strict=True
            ):
                turned = np.ascontiguousarray(
                    truth[view]["rgb"][::-1][::-1, ::-1]
                )  # robosuite's, turned
                element[key] = image_tools.resize_with_pad(turned, 112, 112)
            seen = adapter.websocket_observation(element)
            for view in views:
                np.testing.assert_array_equal(
                    seen["cameras"][view]["rgb"],
                    image_tools.resize_with_pad(truth[view]["rgb"], 112, 112),
                )
                np.testing.assert_allclose(
                    seen["cameras"][view]["K"],
                    resize_intrinsics(truth[view]["K"], (128, 128), (112, 112)),
                    atol=1e-9,
                )
                np.testing.assert_allclose(
                    seen["cameras"][view]["cam_to_base"], truth[view]["cam_to_base"], atol=1e-6
                )
            env.step(np.array([0.8, -0.5, -0.6, 0.0, 0.0, 0.5, 1.0]))
    finally:
        env.close()


def test_every_adapter_is_offered_by_the_command_line():
    import typing

    from fourdvla.cli.serve import ServeOptions
    from fourdvla.serve.adapters import ADAPTERS, Adapter

    offered = typing.get_args(typing.get_type_hints(ServeOptions)["adapter"])
    assert set(offered) == set(ADAPTERS)
    assert all(issubclass(cls, Adapter) and cls.name == name for name, cls in ADAPTERS.items())
