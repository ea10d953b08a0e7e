"""The LIBERO simulator with calibrated RGB-D, the MV-Bench camera rig and a scripted expert.

Needs the ``sim`` extra (``pip install 'fourdvla[sim]'``) to simulate; importing it does not. The
first environment selects a headless renderer (EGL, or OSMesa when EGL is missing) unless
MUJOCO_GL is already set.
"""

from fourdvla.sim.cameras import DEFAULT_CAMERAS, CameraSpec
from fourdvla.sim.env import CONTROL_HZ, MAX_STEPS, WAIT_STEPS, LiberoEnv

__all__ = ["CONTROL_HZ", "DEFAULT_CAMERAS", "MAX_STEPS", "WAIT_STEPS", "CameraSpec", "LiberoEnv"]
