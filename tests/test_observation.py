import copy

import numpy as np
import pytest

from fourdvla.geometry import look_at
from fourdvla.observation import validate_observation


def good_observation() -> dict:
    depth = np.full((24, 32), 1.0, dtype=np.float32)
    depth[0, 0] = 0.0
    depth[1, 1] = np.nan  # missing pixels are fine
    return {
        "instruction": "pick up the bowl",
        "cameras": {
            "agentview": {
                "rgb": np.zeros((24, 32, 3), dtype=np.uint8),
                "depth": depth,
                "K": np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]]),
                "cam_to_base": look_at([1, 0, 1], [0, 0, 0]),
            }
        },
        "state": np.zeros(8, dtype=np.float32),
    }


def test_good_observation_passes_and_is_normalised():
    obs = good_observation()
    obs["cameras"]["agentview"]["depth"] = obs["cameras"]["agentview"]["depth"][..., None]
    out = validate_observation(obs, ["agentview"])
    assert out["cameras"]["agentview"]["depth"].shape == (24, 32)
    assert out["cameras"]["agentview"]["depth"].dtype == np.float32
    assert out["instruction"] == "pick up the bowl"


def _set(obs, path, value):
    target = obs
    for key in path[:-1]:
        target = target[key]
    if value is KeyError:
        del target[path[-1]]
    else:
        target[path[-1]] = value


CAM = ("cameras", "agentview")
FAR = np.array([[1.0, 0, 0, 2e3], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])  # 2 km away
BAD = [
    (("instruction",), KeyError, "instruction: missing"),
    (("instruction",), "  ", "instruction"),
    (("instruction",), 3, "instruction"),
    (("cameras",), {}, "cameras"),
    ((*CAM, "rgb"), np.zeros((24, 32), np.uint8), r"\['rgb'\]: must have shape"),
    ((*CAM, "rgb"), np.zeros((24, 32, 3), np.float32), r"\['rgb'\]: must be uint8"),
    ((*CAM, "depth"), np.ones((24, 32), np.uint16), r"\['depth'\].*millimetres"),
    ((*CAM, "depth"), np.ones((12, 16), np.float32), r"\['depth'\]: size"),
    ((*CAM, "depth"), KeyError, r"\['depth'\]: missing"),
    ((*CAM, "depth"), -np.ones((24, 32), np.float32), r"\['depth'\]: negative"),
    ((*CAM, "K"), np.eye(4), r"\['K'\]: must have shape"),
    ((*CAM, "K"), np.array([[np.nan, 0, 1], [0, 1, 1], [0, 0, 1]]), r"\['K'\]: must be finite"),
    ((*CAM, "K"), np.array([[0.0, 0, 16], [0, 30, 12], [0, 0, 1]]), r"\['K'\]: not a pinhole"),
    ((*CAM, "K"), np.array([[30.0, 0, 16], [0, 30, 12], [0, 1, 1]]), r"\['K'\]: not a pinhole"),
    ((*CAM, "cam_to_base"), np.eye(3), r"\['cam_to_base'\]: must have shape"),
    ((*CAM, "cam_to_base"), np.diag([2.0, 1, 1, 1]), r"\['cam_to_base'\]: not a rigid"),
    ((*CAM, "cam_to_base"), np.diag([1.0, 1, -1, 1]), r"\['cam_to_base'\]: not a rigid"),
    ((*CAM, "cam_to_base"), np.full((4, 4), np.inf), r"\['cam_to_base'\]: must be finite"),
    (("state",), np.zeros((2, 2)), "state"),
    (("state",), np.array([np.nan]), "state"),
    # Finite, but out of physical range: the model's float32 points would overflow.
    ((*CAM, "depth"), np.full((24, 32), 1500.0, np.float32), r"\['depth'\]: values beyond"),
    ((*CAM, "K"), np.array([[1e-3, 0, 16], [0, 30, 12], [0, 0, 1]]), r"\['K'\]: focal"),
    ((*CAM, "K"), np.array([[30.0, 0, 16], [0, 1e7, 12], [0, 0, 1]]), r"\['K'\]: focal"),
    ((*CAM, "K"), np.array([[30.0, 0, 2e6], [0, 30, 12], [0, 0, 1]]), r"\['K'\]: principal"),
    ((*CAM, "K"), np.array([[30.0, 40, 16], [0, 30, 12], [0, 0, 1]]), r"\['K'\]: skew"),
    ((*CAM, "cam_to_base"), FAR, r"\['cam_to_base'\]: translation of 2e\+03 m is beyond"),
    (("instruction",), "pick \ud800 up", r"instruction: not valid Unicode"),
    (("cameras", 7), {}, r"cameras: names must be strings, got 7"),
]


@pytest.mark.parametrize(("path", "value", "message"), BAD)
def test_bad_input_names_the_field(path, value, message):
    obs = copy.deepcopy(good_observation())
    _set(obs, path, value)
    with pytest.raises(ValueError, match=message):
        validate_observation(obs, ["agentview"])


def test_missing_required_camera():
    with pytest.raises(ValueError, match=r"cameras\['wrist'\]: missing"):
        validate_observation(good_observation(), ["agentview", "wrist"])
    with pytest.raises(ValueError, match="observation: must be a dict"):
        validate_observation([1, 2])


def test_tensors_flipped_views_and_iterators_are_accepted():
    torch = pytest.importorskip("torch")
    obs = good_observation()
    camera = obs["cameras"]["agentview"]
    rgb = np.random.default_rng(0).integers(0, 256, (24, 32, 3), dtype=np.uint8)
    camera["rgb"] = rgb[::-1]  # LIBERO's usual vertical flip: negative strides
    camera["depth"] = torch.from_numpy(camera["depth"]).to(torch.bfloat16)
    out = validate_observation(obs, (name for name in ["agentview"]))["cameras"]["agentview"]
    assert out["rgb"].flags.c_contiguous and out["depth"].flags.c_contiguous
    np.testing.assert_array_equal(out["rgb"], rgb[::-1])
    assert out["depth"].dtype == np.float32 and out["depth"][2, 2] == 1.0
    assert np.isnan(out["depth"][1, 1])
