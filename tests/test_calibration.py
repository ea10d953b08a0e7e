"""Calibration as deploy-time configuration: the file's checks, and a server that fills in K,
cam_to_base (fixed and eye-in-hand) and missing depth, giving the in-process actions."""

import json
import logging

import numpy as np
import pytest
import yaml
from helpers import randomise_spatial_embedding, small_model
from scipy.spatial.transform import Rotation
from served import Served

from fourdvla.calibration import load_calibration, parse_calibration
from fourdvla.cli import main
from fourdvla.client import PolicyClient
from fourdvla.geometry import scale_intrinsics
from fourdvla.policy import FourDVLAPolicy
from fourdvla.serve.adapters import Native

EE_ROTATION = Rotation.from_euler("xyz", [np.pi, 0.0, 0.3])  # pointing down, turned about z


def ee_state(observation) -> np.ndarray:
    """The project's proprio layout: position (m), extrinsic xyz Euler (rad), base frame."""
    return np.concatenate([observation["state"], EE_ROTATION.as_euler("xyz")]).astype(np.float32)


def ee_pose(observation) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = EE_ROTATION.as_matrix(), observation["state"]
    return pose


def cell(episode, scale: float = 2.0) -> dict:
    """The synthetic cell's calibration file: K stated for images ``scale`` times the size of
    the episode's, the front camera fixed, the wrist camera eye-in-hand."""
    first = episode[0]
    height, width = first["cameras"]["agentview"]["rgb"].shape[:2]
    size = [round(height * scale), round(width * scale)]
    wrist = first["cameras"]["wrist"]
    return {
        "cameras": {
            "agentview": {
                "image_size": size,
                "K": scale_intrinsics(first["cameras"]["agentview"]["K"], scale, scale).tolist(),
                "cam_to_base": first["cameras"]["agentview"]["cam_to_base"].tolist(),
            },
            "wrist": {
                "image_size": size,
                "K": scale_intrinsics(wrist["K"], scale, scale).tolist(),
                "cam_to_ee": (np.linalg.inv(ee_pose(first)) @ wrist["cam_to_base"]).tolist(),
            },
        }
    }


@pytest.fixture(scope="module")
def model():
    model = small_model(views=("agentview", "wrist"), window=5, num_frames=3)
    randomise_spatial_embedding(model)  # so that K, the poses and depth change the actions
    return model


@pytest.fixture(scope="module")
def server(model, episode):
    with Served(model, adapter=Native(model, parse_calibration(cell(episode)))) as running:
        yield running


def stripped(observation, keep=("rgb", "depth")) -> dict:
    """What a robot with a calibration file on the server sends."""
    cameras = {
        name: {k: v for k, v in camera.items() if k in keep}
        for name, camera in observation["cameras"].items()
    }
    return {
        "instruction": observation["instruction"],
        "cameras": cameras,
        "state": ee_state(observation),
    }


def test_the_server_fills_in_k_and_poses(model, server, episode):
    reference = FourDVLAPolicy(model)
    with PolicyClient(port=server.config.port, timeout=60) as client:
        assert client.metadata["calibrated_cameras"] == {
            "agentview": "fixed",
            "wrist": "eye-in-hand",
        }
        for obs in episode[:4]:
            got = client.infer(stripped(obs))
            np.testing.assert_allclose(got["actions"], reference.step(obs), atol=1e-5)
            assert "missing_depth" not in got
        # What a request sends wins: its own K (a narrower lens) over the file's.
        narrow = {name: dict(camera) for name, camera in episode[4]["cameras"].items()}
        narrow["agentview"]["K"] = scale_intrinsics(narrow["agentview"]["K"], 1.5, 1.5)
        sent = stripped(episode[4])
        sent["cameras"]["agentview"]["K"] = narrow["agentview"]["K"]
        expected = reference.step({**episode[4], "cameras": narrow})
        np.testing.assert_allclose(client.infer(sent)["actions"], expected, atol=1e-5)
    # The wrist pose comes from the state: a wrong state moves the camera, and the actions.
    with PolicyClient(port=server.config.port, timeout=60) as client:
        sent = stripped(episode[0])
        sent["state"] = sent["state"] + np.float32([0.2, 0, 0, 0, 0, 0])
        moved = client.infer(sent)["actions"]
    assert np.abs(moved - FourDVLAPolicy(model).step(episode[0])).max() > 1e-3


def test_missing_depth_skips_the_embedding_and_says_so(model, server, episode, caplog):
    blind = [
        {
            **o,
            "cameras": {
                n: {**c, "depth": np.zeros_like(c["depth"])} for n, c in o["cameras"].items()
            },
        }
        for o in episode[:3]
    ]
    reference, seeing = FourDVLAPolicy(model), FourDVLAPolicy(model)
    with caplog.at_level(logging.WARNING, logger="fourdvla.serve.adapters"):
        with PolicyClient(port=server.config.port, timeout=60) as client:
            for obs, zero in zip(episode[:3], blind, strict=True):
                reply = client.infer(stripped(obs, keep=("rgb",)))
                assert reply["missing_depth"] == ["agentview", "wrist"]
                np.testing.assert_allclose(reply["actions"], reference.step(zero), atol=1e-5)
                with_depth = seeing.step(obs)
    assert np.abs(reply["actions"] - with_depth).max() > 1e-3  # depth mattered
    told = [r for r in caplog.records if "send no depth" in r.getMessage()]
    assert len(told) == 1 and "['agentview', 'wrist']" in told[0].getMessage()


def test_requests_the_calibration_cannot_complete_are_refused(server, episode):
    def error(observation) -> str:
        with PolicyClient(port=server.config.port, timeout=60) as client:
            with pytest.raises(RuntimeError) as caught:
                client.infer(observation)
        return str(caught.value)

    no_state = stripped(episode[0])
    del no_state["state"]
    assert "state: an eye-in-hand camera's pose" in error(no_state)
    cropped = stripped(episode[0])
    cropped["cameras"]["agentview"]["rgb"] = cropped["cameras"]["agentview"]["rgb"][:, :64]
    cropped["cameras"]["agentview"]["depth"] = cropped["cameras"]["agentview"]["depth"][:, :64]
    message = error(cropped)
    assert "cameras['agentview']: a 96x64 image does not have the aspect ratio" in message


def write(tmp_path, content, name="cams.yaml"):
    path = tmp_path / name
    path.write_text(content if isinstance(content, str) else yaml.safe_dump(content))
    return path


def test_a_json_file_reads_as_the_yaml_one(tmp_path, episode):
    data = cell(episode)
    from_yaml = load_calibration(write(tmp_path, data))
    from_json = load_calibration(write(tmp_path, json.dumps(data), "cams.json"))
    for name in ("agentview", "wrist"):
        np.testing.assert_array_equal(from_yaml.cameras[name].K, from_json.cameras[name].K)
    assert from_json.cameras["wrist"].eye_in_hand and not from_json.cameras["agentview"].eye_in_hand


def broken(episode, change) -> dict:
    data = cell(episode)
    change(data)
    return data


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            lambda d: d["cameras"]["agentview"]["cam_to_base"][0].__setitem__(0, 2.0),
            "cameras.agentview.cam_to_base: not a rigid transform",
        ),
        (
            lambda d: d["cameras"]["wrist"]["K"][1].__setitem__(1, -300.0),
            "cameras.wrist.K: not a pinhole intrinsics matrix",
        ),
        (lambda d: d["cameras"]["wrist"].pop("K"), "cameras.wrist.K: missing"),
        (
            lambda d: d["cameras"]["agentview"]["K"][0].__setitem__(2, float("nan")),
            "cameras.agentview.K: must be finite numbers",
        ),
        (
            lambda d: d["cameras"]["wrist"].__setitem__("cam_to_base", np.eye(4).tolist()),
            "cameras.wrist: give exactly one of cam_to_base",
        ),
        (
            lambda d: d["cameras"]["agentview"].__setitem__("image_size", [96]),
            "cameras.agentview.image_size: must be [height, width]",
        ),
        (
            lambda d: d["cameras"]["agentview"].__setitem__("k", 1),
            "cameras.agentview: unknown keys ['k']",
        ),
        (
            lambda d: d.__setitem__("end_effector", {"rotation": "quat"}),
            "end_effector.rotation: 'quat' is not one of",
        ),
        (
            lambda d: d.__setitem__("end_effector", {"state_to_base": (2 * np.eye(4)).tolist()}),
            "end_effector.state_to_base: not a rigid transform",
        ),
    ],
)
def test_file_errors_name_the_camera_and_the_field(tmp_path, episode, change, message):
    path = write(tmp_path, broken(episode, change))
    with pytest.raises(ValueError, match="^" + str(path) + ": " + message.replace("[", r"\[")):
        load_calibration(path)


def test_serve_refuses_a_bad_file_before_loading_and_a_view_the_model_lacks(
    tmp_path, episode, capsys
):
    checkpoint = tmp_path / "ckpt"
    small_model(views=("agentview",)).save_pretrained(checkpoint)
    bad = write(tmp_path, broken(episode, lambda d: d["cameras"]["wrist"].pop("K")))
    assert main(["serve", str(checkpoint), "--cameras", str(bad), "--port", "1"]) == 2
    assert f"{bad}: cameras.wrist.K: missing" in capsys.readouterr().err
    other = write(tmp_path, cell(episode), "other.yaml")  # calibrates a wrist the model lacks
    assert main(["serve", str(checkpoint), "--cameras", str(other), "--port", "1"]) == 2
    assert (
        "cameras.wrist: not a view of the model (its views: ['agentview'])"
        in capsys.readouterr().err
    )


def synthetic_store(root, episode) -> str:
    """The synthetic episode as a simulator episode of a store (its calibration is the truth),
    with the end-effector pose as its proprioception."""
    from fourdvla.data.episode import Episode
    from fourdvla.data.store import EpisodeStore

    cameras = {
        name: {
            key: np.stack([o["cameras"][name][key] for o in episode])
            for key in ("rgb", "depth", "K", "cam_to_base")
        }
        for name in ("agentview", "wrist")
    }
    EpisodeStore(root, create=True).write(
        "synthetic",
        Episode(
            instruction=episode[0]["instruction"],
            actions=np.zeros((len(episode), 7), np.float32),
            cameras=cameras,
            timestamps=np.arange(len(episode)) / 10.0,
            proprio=np.stack([ee_state(o) for o in episode]),
            metadata={"simulator": "fourdvla.synthetic (ray-cast)", "control_hz": 10},
        ),
    )
    return str(root)


def test_calib_check_against_the_truth(tmp_path, episode, capsys):
    import imageio.v3 as iio

    store = synthetic_store(tmp_path / "store", episode)
    right = write(tmp_path, cell(episode))
    out = tmp_path / "right"
    assert main(["calib", "check", "--cameras", str(right), store, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "against the simulator's truth" in printed and "agentview" in printed
    report = json.loads((out / "calib_check.json").read_text())
    for name in ("agentview", "wrist"):
        camera = report["cameras"][name]
        # float32 proprioception: the wrist pose is right to about 1e-7 m
        assert camera["error_px"]["max"] < 1e-3 and camera["position_error_m"]["max"] < 1e-6
        assert camera["in_view_fraction"] == 1.0  # the hand is in front of both cameras
    assert {"overlay_agentview.png", "overlay_wrist.png", "overlay.mp4", "pointcloud.png"} <= set(
        report["outputs"]
    )
    video = iio.imread(out / "overlay.mp4", plugin="pyav")
    assert video.shape[0] == len(episode) and video.shape[2] >= 2 * 256  # both cameras, enlarged
    cloud = iio.imread(out / "pointcloud.png")
    assert cloud.shape[:2] == (550, 1100) and cloud.std() > 10  # something is drawn
    # The red cross is drawn where the hand projects: the overlay differs from the frames there.
    overlay = iio.imread(out / "overlay_agentview.png")
    assert (overlay[..., 0] == 255).any() and (overlay[..., 1] == 40).any()

    # The front camera 5 cm off along its own x axis: the reported error is the pinhole's.
    shifted = cell(episode)
    pose = np.array(shifted["cameras"]["agentview"]["cam_to_base"])
    pose[:3, 3] += 0.05 * pose[:3, 0]
    shifted["cameras"]["agentview"]["cam_to_base"] = pose.tolist()
    wrong = tmp_path / "wrong"
    main(
        [
            "calib",
            "check",
            "--cameras",
            str(write(tmp_path, shifted, "wrong.yaml")),
            store,
            "--out",
            str(wrong),
        ]
    )
    camera = json.loads((wrong / "calib_check.json").read_text())["cameras"]["agentview"]
    errors = []
    for obs in episode:  # independently: pinhole projection by hand, both poses
        truth = obs["cameras"]["agentview"]
        K = truth["K"]
        uvs = []
        for cam_to_base in (truth["cam_to_base"], pose):
            p = np.linalg.inv(cam_to_base) @ np.append(obs["state"], 1.0)
            uvs.append((K @ p[:3])[:2] / p[2])
        errors.append(np.linalg.norm(uvs[0] - uvs[1]))
    assert camera["error_px"]["mean"] == pytest.approx(np.mean(errors), rel=1e-6)
    assert camera["error_px"]["max"] == pytest.approx(np.max(errors), rel=1e-6)
    assert camera["error_px"]["mean"] > 3  # a few pixels at this size: visible
    assert camera["position_error_m"]["max"] == pytest.approx(0.05, rel=1e-6)


@pytest.mark.slow
def test_calib_check_on_a_libero_episode(tmp_path, capsys):
    """A recorded LIBERO episode: a file made from its first step's truth (the wrist's hand-eye
    from the proprioception) fits every step, and the hand is in the front camera's view."""
    pytest.importorskip("libero.libero", reason="needs the sim extra")
    from fourdvla.data.libero import libero_episode
    from fourdvla.data.store import EpisodeStore
    from fourdvla.sim.env import LiberoEnv
    from fourdvla.sim.rollout import rollout

    env = LiberoEnv(
        "libero_spatial",
        0,
        ("agentview", "robot0_eye_in_hand"),
        height=64,
        width=64,
        hard_reset=False,
    )
    moves = np.tile(np.float32([0.6, 0.3, -0.6, 0, 0, 0.3, 1]), (12, 1))  # sweep and turn the hand
    run = rollout(env, 0, actions=moves)
    episode = libero_episode(env, run.states, run.actions, np.arange(len(run.actions)), run.success)
    env.close()
    EpisodeStore(tmp_path / "store", create=True).write("libero", episode)
    front, wrist = episode.cameras["agentview"], episode.cameras["robot0_eye_in_hand"]
    pose0 = np.eye(4)
    pose0[:3, :3] = Rotation.from_euler("xyz", episode.proprio[0, 3:6]).as_matrix()
    pose0[:3, 3] = episode.proprio[0, :3]
    data = {
        "cameras": {
            "agentview": {
                "image_size": [64, 64],
                "K": front["K"][0].tolist(),
                "cam_to_base": front["cam_to_base"][0].tolist(),
            },
            "robot0_eye_in_hand": {
                "image_size": [64, 64],
                "K": wrist["K"][0].tolist(),
                "cam_to_ee": (np.linalg.inv(pose0) @ wrist["cam_to_base"][0]).tolist(),
            },
        }
    }
    out = tmp_path / "out"
    argv = ["calib", "check", "--cameras", str(write(tmp_path, data)), str(tmp_path / "store")]
    assert main([*argv, "--out", str(out)]) == 0
    report = json.loads((out / "calib_check.json").read_text())
    assert report["truth"] and report["steps"] == 12
    assert report["cameras"]["agentview"]["error_px"]["max"] < 1e-6
    assert report["cameras"]["agentview"]["in_view_fraction"] == 1.0
    hand = report["cameras"]["robot0_eye_in_hand"]
    # The hand moved and turned, yet its camera follows from the state (float32 proprio).
    assert hand["position_error_m"]["max"] < 1e-4 and hand["rotation_error_deg"]["max"] < 0.05


def test_resized_intrinsics_is_the_geometry_modules():
    from fourdvla.calibration import resized_intrinsics
    from fourdvla.geometry import crop_intrinsics, resize_intrinsics

    K = np.array([[300.0, 0.4, 130.0], [0.0, 310.0, 120.0], [0.0, 0.0, 1.0]])
    expected = crop_intrinsics(resize_intrinsics(K, (256, 320), (179, 224)), -22, -3)
    np.testing.assert_allclose(resized_intrinsics(K, (256, 320), (179, 224), (3, 22)), expected)
    np.testing.assert_allclose(
        resized_intrinsics(K, (256, 320), (128, 160)), K * [[0.5], [0.5], [1]]
    )
