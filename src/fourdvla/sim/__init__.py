"""The LIBERO simulator with calibrated RGB-D, the MV-Bench camera rig and a scripted expert.

Needs the ``sim`` extra (``pip install 'fourdvla[sim]'``). Importing this package selects a
headless renderer (EGL, or OSMesa when EGL is missing) unless MUJOCO_GL is already set.
"""

from fourdvla.sim.env import DEFAULT_CAMERAS, MAX_STEPS, WAIT_STEPS, CameraSpec, LiberoEnv

__all__ = ["DEFAULT_CAMERAS", "MAX_STEPS", "WAIT_STEPS", "CameraSpec", "LiberoEnv"]
