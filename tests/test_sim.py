"""LIBERO wrapper tests. One simulator per module (creating one takes ~5 s); a few short episodes.

The 50-init-state expert evaluation is ``benchmarks/expert_success.py``; the slow tests here
(``-m slow``) run a handful of whole expert episodes.
"""

import numpy as np
import pytest

pytest.importorskip("libero.libero", reason="needs the sim extra")
h5py = pytest.importorskip("h5py")

from fourdvla.data.libero import RecordJob, record
from fourdvla.data.store import EpisodeStore
from fourdvla.geometry import backproject, project
from fourdvla.observation import validate_observation
from fourdvla.sim import LiberoEnv
from fourdvla.sim.cameras import LIBERO_TABLETOP_RIG, TEST_AZIMUTHS
from fourdvla.sim.expert import expert_for_task
from fourdvla.sim.rig import workspace_visibility

RIG = LIBERO_TABLETOP_RIG.cameras([0, *TEST_AZIMUTHS])
CAMERAS = ("agentview", "robot0_eye_in_hand", *(spec.name for spec in RIG))
TABLE_TOP_WORLD_Z = 0.90


@pytest.fixture(scope="module")
def env():
    env = LiberoEnv("libero_spatial", 0, cameras=CAMERAS, extra_cameras=RIG, hard_reset=False)
    yield env
    env.close()


def fit_table_plane(points: np.ndarray) -> np.ndarray:
    """Least-squares plane z = a x + b y + c through the dominant horizontal surface."""
    points = points[np.isfinite(points).all(axis=1)]
    hist, edges = np.histogram(points[:, 2], bins=np.arange(-0.2, 0.3, 0.004))
    mode = edges[hist.argmax()] + 0.002
    keep = np.abs(points[:, 2] - mode) < 0.01
    for _ in range(3):  # refit on the inliers of the previous fit
        design = np.c_[points[keep, :2], np.ones(keep.sum())]
        coef, *_ = np.linalg.lstsq(design, points[keep, 2], rcond=None)
        residual = points[:, 2] - np.c_[points[:, :2], np.ones(len(points))] @ coef
        keep = np.abs(residual) < 0.004
    return coef


def test_table_top_is_one_plane_from_every_camera(env):
    obs = env.reset(0)
    table_z_base = TABLE_TOP_WORLD_Z - env.base_pose()[2, 3]
    centre = np.array([0.55, 0.1, 1.0])  # near the middle of the workspace, base frame
    heights = {}
    for name in ("agentview", "mv_045", "mv_090"):
        cam = obs["cameras"][name]
        coef = fit_table_plane(
            backproject(cam["depth"], cam["K"], cam["cam_to_base"]).reshape(-1, 3)
        )
        heights[name] = float(centre @ coef)
        assert np.hypot(coef[0], coef[1]) < 0.02  # horizontal: under ~1 degree of tilt
    assert max(heights.values()) - min(heights.values()) < 0.01, heights
    for height in heights.values():
        assert abs(height - table_z_base) < 0.01, (heights, table_z_base)


def test_gripper_pixels_lie_around_the_gripper(env):
    """Project the gripper into each camera and check the depth of its own pixels."""
    import mujoco

    env.reset(0, render=False)
    for _ in range(10):
        obs, *_ = env.step([0.5, 0.3, -0.5, 0, 0, 0, 0])
    sim = env.sim
    gripper = {sim.model.body_name2id(n) for n in sim.model.body_names if n.startswith("gripper0_")}
    is_gripper = np.array([sim.model.geom_bodyid[g] in gripper for g in range(sim.model.ngeom)])
    eef = env.eef_position()
    for name in ("agentview", "robot0_eye_in_hand", "mv_045", "mv_090"):
        cam = obs["cameras"][name]
        seg = sim.render(camera_name=name, width=env.width, height=env.height, segmentation=True)
        seg = seg[::-1]
        mask = (seg[..., 0] == int(mujoco.mjtObj.mjOBJ_GEOM)) & is_gripper[
            np.clip(seg[..., 1], 0, sim.model.ngeom - 1)
        ]
        assert mask.sum() > 50, name
        # The grip site projects into the middle of the gripper's pixels.
        uv, _ = project(eef, cam["K"], cam["cam_to_base"])
        rows, cols = np.nonzero(mask)
        assert (
            cols.min() - 2 <= uv[0] <= cols.max() + 3 and rows.min() - 2 <= uv[1] <= rows.max() + 3
        )
        # Their depth puts them on the gripper: the fingers 4-5 cm from the site, the hand
        # about 10 cm above it.
        points = backproject(cam["depth"], cam["K"], cam["cam_to_base"])[mask]
        distance = np.linalg.norm(points - eef, axis=1)
        assert distance.min() < 0.06, (name, distance.min())
        assert np.median(distance) < 0.15, (name, np.median(distance))


def test_observation_contract_and_action_directions(env):
    obs = env.reset(1)
    validate_observation(obs, CAMERAS)
    assert obs["state"].shape == (8,) and env.steps == 0
    start = env.eef_position()
    for _ in range(8):
        obs, _, done = env.step([1.0, 0, 0, 0, 0, 0, 0])
    moved = env.eef_position() - start
    assert moved[0] > 0.05 and abs(moved[1]) < 0.02  # +x in the base frame moves +x
    open_fingers = obs["state"][6] - obs["state"][7]
    for _ in range(12):
        obs, *_ = env.step([0, 0, 0.5, 0, 0, 0, 1.0])  # up, closing
    assert obs["state"][6] - obs["state"][7] < open_fingers - 0.03  # closed
    assert env.steps == 20 and not done


def test_rig_azimuth_zero_is_agentview(env):
    sim = env.sim
    agentview = sim.model.camera_name2id("agentview")
    position = sim.data.cam_xpos[agentview]
    forward = -sim.data.cam_xmat[agentview].reshape(3, 3)[:, 2]
    spec = LIBERO_TABLETOP_RIG.camera(0)
    np.testing.assert_allclose(spec.position, position, atol=1e-3)
    # The agentview optical axis passes through the rig's aim point.
    to_target = np.asarray(spec.target) - position
    assert np.linalg.norm(np.cross(forward, to_target / np.linalg.norm(to_target))) < 1e-3
    assert sim.model.cam_fovy[agentview] == spec.fovy
    obs = env.reset(0)
    a, b = obs["cameras"]["agentview"], obs["cameras"]["mv_000"]
    np.testing.assert_allclose(a["cam_to_base"], b["cam_to_base"], atol=1e-3)
    assert np.abs(a["rgb"].astype(int) - b["rgb"]).mean() < 2


def test_no_test_view_is_blocked(env):
    for init_state in (0, 7):
        env.reset(init_state, render=False)
        for azimuth in TEST_AZIMUTHS:
            assert workspace_visibility(env, f"mv_{azimuth:03d}") > 0.6, (azimuth, init_state)


def test_seeded_resets_are_reproducible(env):
    def run():
        env.reset(3, seed=7, render=False)
        for _ in range(5):
            env.step([0.3, -0.2, 0.1, 0, 0, 0.1, 1], render=False)
        return env.get_state()

    np.testing.assert_array_equal(run(), run())


def test_step_limit_ends_the_episode(env):
    env.reset(2, render=False)
    for _ in range(env.max_steps - 1):
        _, _, done = env.step(np.zeros(7), render=False)
        assert not done
    _, success, done = env.step(np.zeros(7), render=False)
    assert done and not success and env.steps == 220


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (np.zeros(6), r"shape \(7,\)"),
        ([0, 0, np.nan, 0, 0, 0, 0], "finite"),
        ([0, 0, 0, np.inf, 0, 0, 1], "finite"),
    ],
)
def test_bad_actions_are_refused(env, action, message):
    env.reset(0, render=False)
    before = env.get_state()
    with pytest.raises(ValueError, match=message):
        env.step(action)
    np.testing.assert_array_equal(env.get_state(), before)


def test_bad_task_and_init_state(env):
    with pytest.raises(ValueError, match="suite"):
        LiberoEnv("libero_100", 0)
    with pytest.raises(ValueError, match="task"):
        LiberoEnv("libero_spatial", 10)
    with pytest.raises(ValueError, match="init_state"):
        env.reset(50)
    with pytest.raises(ValueError, match="not requested"):
        env.camera("frontview")


def test_hard_reset_keeps_added_cameras():
    spec = LIBERO_TABLETOP_RIG.camera(90)
    env = LiberoEnv(
        "libero_spatial",
        1,
        cameras=(spec.name,),
        extra_cameras=[spec],
        height=64,
        width=64,
        hard_reset=True,
    )
    first = env.reset(0)["cameras"][spec.name]
    second = env.reset(0)["cameras"][spec.name]  # the model is rebuilt from its XML
    np.testing.assert_allclose(first["cam_to_base"], second["cam_to_base"], atol=1e-9)
    np.testing.assert_allclose(
        second["cam_to_base"][:3, 3], np.asarray(spec.position) - env.base_pose()[:3, 3], atol=1e-9
    )
    # LIBERO re-samples the fixtures' placement (cabinet, stove) by a few mm at a hard reset, so
    # the two renders agree almost everywhere but not exactly.
    assert np.mean(np.abs(first["depth"] - second["depth"]) < 0.01) > 0.8
    env.close()


def test_record_replays_actions_into_the_episode_store(tmp_path):
    actions = np.zeros((6, 7), dtype=np.float32)
    actions[:, 0] = 0.5
    actions[3:, 6] = 1.0
    job = RecordJob(
        "libero_spatial",
        0,
        init_state=4,
        out=str(tmp_path),
        cameras=("agentview",),
        rig=(45,),
        height=64,
        width=80,
        actions=actions,
    )
    summary = record(job)
    assert summary == {
        "status": "written",
        "reason": None,
        "name": job.name,
        "success": False,
        "steps": 6,
    }
    store = EpisodeStore(tmp_path)
    assert store.names() == ["libero_spatial_task00_init04"]
    assert not list(tmp_path.rglob("*.partial"))
    with store.open(job.name) as episode:
        assert episode.instruction.startswith("pick up the black bowl")
        assert episode.metadata["init_state"] == 4 and episode.metadata["source"] == "replay"
        assert episode.metadata["action_rotation"] == "rotvec"  # OSC_POSE's axis-angle deltas
        np.testing.assert_array_equal(episode.actions, actions)
        np.testing.assert_allclose(episode.timestamps, np.arange(6) / 20)
        assert episode.cameras == ["agentview", "mv_045"]
        assert episode.image_size("mv_045") == (64, 80)
        frame = episode.frame("mv_045", 5)
        agentview = episode.frame("agentview", 5)
        states, xml = episode.extra("states"), episode.extra("model_xml").decode()
    # A fresh render of a recorded state, in the recorded scene, gives the recorded frame.
    env = LiberoEnv(
        "libero_spatial",
        0,
        cameras=("mv_045", "agentview"),
        extra_cameras=LIBERO_TABLETOP_RIG.cameras([45]),
        height=64,
        width=80,
        hard_reset=False,
    )
    env.load_model_xml(xml)
    env.set_state(states[5])
    # Depth is stored in millimetres, and the XML keeps 6 significant digits of the fixtures'
    # placement: within a couple of millimetres.
    np.testing.assert_allclose(env.camera("mv_045")["depth"], frame["depth"], atol=2e-3)
    np.testing.assert_allclose(
        env.camera("agentview")["cam_to_base"], agentview["cam_to_base"], atol=1e-6
    )
    env.close()
    assert record(job)["status"] == "present"  # a re-run skips what is done


def run_expert(suite: str, task: int, init_state: int) -> tuple[bool, int]:
    """One whole expert episode under the evaluation protocol, physics only."""
    env = LiberoEnv(suite, task, cameras=(), hard_reset=False)
    try:
        env.reset(init_state, seed=0, render=False)
        expert = expert_for_task(suite, task, env.raw)
        expert.reset(env.raw)
        success = False
        while not success and env.steps < env.max_steps:
            _, success, _ = env.step(env.from_libero_action(expert.act(env.raw)), render=False)
        return success, env.steps
    finally:
        env.close()


def test_expert_solves_an_episode():
    success, steps = run_expert("libero_spatial", 0, 0)
    assert success and steps < 150


@pytest.mark.slow
@pytest.mark.parametrize("task", range(10))
def test_expert_solves_every_libero_spatial_task(task):
    for init_state in (0, 25):
        success, _ = run_expert("libero_spatial", task, init_state)
        assert success, f"task {task}, init state {init_state}"
