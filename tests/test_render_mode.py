"""The fast render mode (no multisampling): the same scene, geometry and calibration, and it
survives the hard resets that rebuild the simulation."""

import numpy as np
import pytest

pytest.importorskip("libero.libero", reason="needs the sim extra")

from fourdvla.sim import LiberoEnv


def test_rendering_without_multisampling_keeps_the_scene_and_its_geometry():
    views = {}
    for antialias in (True, False):
        env = LiberoEnv(
            "libero_spatial", 0, cameras=("agentview",), hard_reset=True, antialias=antialias
        )
        views[antialias] = env.reset(3)["cameras"]["agentview"]
        samples = env.sim.model._model.vis.quality.offsamples
        assert samples == (4 if antialias else 0)
        if not antialias:
            env.reset(4)  # a hard reset rebuilds the model with its default, 4
            env.camera("agentview")
            assert env.sim.model._model.vis.quality.offsamples == 0
        env.close()
    smooth, fast = views[True], views[False]
    np.testing.assert_array_equal(fast["K"], smooth["K"])
    np.testing.assert_allclose(fast["cam_to_base"], smooth["cam_to_base"], atol=1e-9)
    both = (fast["depth"] > 0) & (smooth["depth"] > 0)
    assert both.mean() > 0.99
    error = np.abs(fast["depth"] - smooth["depth"])[both]
    # Within millimetres on surfaces (depth-buffer precision); edges differ by whole surfaces.
    assert np.median(error) < 0.005 and np.mean(error < 0.01) > 0.9
    assert np.abs(fast["rgb"].astype(int) - smooth["rgb"]).mean() < 8
