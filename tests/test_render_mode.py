"""The render modes: the same scene, calibration and geometry in all of them, and the fast mode
(no multisampling, no reflections) keeps through the hard resets that rebuild the simulation.
Without reflections the depth is the scene's own, as a ray cast finds it; with them, MuJoCo's
mirror pass leaves the mirrored scene's depth on reflective surfaces."""

import numpy as np
import pytest

pytest.importorskip("libero.libero", reason="needs the sim extra")

from fourdvla.sim import LiberoEnv
from fourdvla.sim.env import RENDER_MODES, render_mode


def views_in(mode: str, hard_reset: bool = False, state: int = 3):
    antialias, reflections = RENDER_MODES[mode]
    env = LiberoEnv(
        "libero_spatial",
        0,
        cameras=("agentview",),
        hard_reset=hard_reset,
        antialias=antialias,
        reflections=reflections,
    )
    return env, env.reset(state)["cameras"]["agentview"]


def ray_cast_depth(env, view, pixels) -> np.ndarray:
    """z-depth (m) at (row, column) pixel centres from MuJoCo's ray cast on the visible geoms:
    an independent measure of the scene's surfaces."""
    import mujoco

    K, cam_to_world = view["K"], env.base_pose() @ view["cam_to_base"]
    groups = np.asarray(env.sim._render_context_offscreen.vopt.geomgroup, dtype=np.uint8)
    hit = np.zeros(1, np.int32)
    out = []
    for row, col in pixels:
        ray = np.array([(col + 0.5 - K[0, 2]) / K[0, 0], (row + 0.5 - K[1, 2]) / K[1, 1], 1.0])
        direction = cam_to_world[:3, :3] @ ray
        norm = np.linalg.norm(direction)
        model, data = env.sim.model._model, env.sim.data._data
        distance = mujoco.mj_ray(
            model, data, cam_to_world[:3, 3], direction / norm, groups, 1, -1, hit
        )
        out.append(distance / norm if distance >= 0 else 0.0)
    return np.array(out)


def test_the_fast_mode_has_the_scene_s_own_depth_and_the_same_calibration():
    envs, views = {}, {}
    for mode in RENDER_MODES:
        envs[mode], views[mode] = views_in(mode)
    fast, no_msaa = views["fast"], views["no-msaa"]
    for view in views.values():
        np.testing.assert_array_equal(view["K"], fast["K"])
        np.testing.assert_array_equal(view["cam_to_base"], fast["cam_to_base"])
    rng = np.random.default_rng(0)
    pixels = rng.integers(0, 128, (200, 2))
    truth = ray_cast_depth(envs["fast"], fast, pixels)
    surface = truth > 0
    assert surface.mean() > 0.9
    got = fast["depth"][pixels[:, 0], pixels[:, 1]]
    np.testing.assert_allclose(got[surface], truth[surface], atol=2e-3)  # depth-buffer precision
    # With reflections the depth on reflective surfaces is the mirror image's, not the surface's.
    wrong = np.abs(no_msaa["depth"] - fast["depth"]) > 0.01
    assert 0.01 < wrong.mean() < 0.3
    rows, cols = np.nonzero(wrong)
    picked = rng.choice(len(rows), 30, replace=False)
    where = np.stack([rows[picked], cols[picked]], axis=1)
    truth = ray_cast_depth(envs["fast"], fast, where)
    np.testing.assert_allclose(fast["depth"][where[:, 0], where[:, 1]], truth, atol=2e-3)
    assert np.median(np.abs(no_msaa["depth"][where[:, 0], where[:, 1]] - truth)) > 0.01
    # The colour differs only slightly: the mirror images are gone, the scene is the same.
    assert np.abs(fast["rgb"].astype(int) - no_msaa["rgb"]).mean() < 8
    for env in envs.values():
        env.close()


def test_the_fast_mode_survives_hard_resets_and_multisampling_changes_only_edges():
    env, _ = views_in("fast", hard_reset=True)
    env.reset(4)  # a hard reset rebuilds the model (4x multisampling) and its render context
    env.camera("agentview")
    context = env.sim._render_context_offscreen
    assert env.sim.model._model.vis.quality.offsamples == 0
    import mujoco

    assert context.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] == 0
    env.close()
    env, smooth = views_in("libero", hard_reset=True)
    assert env.sim.model._model.vis.quality.offsamples == 4
    env.close()
    env, plain = views_in("no-msaa", hard_reset=True)
    env.close()
    both = (plain["depth"] > 0) & (smooth["depth"] > 0)
    assert both.mean() > 0.99
    error = np.abs(plain["depth"] - smooth["depth"])[both]
    # Within millimetres on surfaces (depth-buffer precision); edges differ by whole surfaces.
    assert np.median(error) < 0.005 and np.mean(error < 0.01) > 0.9
    assert np.abs(plain["rgb"].astype(int) - smooth["rgb"]).mean() < 8


def test_every_render_mode_has_its_name():
    assert [render_mode(*flags) for flags in RENDER_MODES.values()] == list(RENDER_MODES)


def test_the_options_offer_every_render_mode():
    import typing

    from fourdvla.cli.args import RenderName

    assert set(typing.get_args(RenderName)) == set(RENDER_MODES)
