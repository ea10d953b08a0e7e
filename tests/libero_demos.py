"""LIBERO demo files in LIBERO's layout, made with the simulator (the original files cannot be
downloaded here), for the re-rendering tests."""

import json

import h5py
import numpy as np

from fourdvla.sim import LiberoEnv


def write_libero_file(path, suite, task, demos):
    """A demo file in LIBERO's layout: states before each action, LIBERO actions (gripper -1 / +1),
    the compiled scene as ``model_file``, the BDDL file in the ``data`` attributes."""
    env = LiberoEnv(suite, task, cameras=(), hard_reset=False)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        bddl = f"libero/libero/bddl_files/{env.task.problem_folder}/{env.task.bddl_file}"
        data.attrs["env_args"] = json.dumps(
            {"type": 1, "env_name": "Libero", "env_kwargs": {"bddl_file_name": bddl}}
        )
        data.attrs["problem_info"] = json.dumps({"language_instruction": env.instruction})
        for i, (init_state, actions) in enumerate(demos):
            env.reset(init_state, render=False)
            states = []
            for action in actions:
                states.append(env.get_state())
                env.raw.step(action)
            g = data.create_group(f"demo_{i}")
            g.create_dataset("actions", data=np.asarray(actions))
            g.create_dataset("states", data=np.stack(states))
            g.create_dataset("obs/agentview_rgb", data=np.zeros((len(actions), 8, 8, 3), np.uint8))
            g.attrs["model_file"] = env.model_xml()
            g.attrs["num_samples"] = len(actions)
    env.close()


def short_demo(seed, steps=10, noops=3):
    rng = np.random.default_rng(seed)
    moves = np.concatenate(
        [rng.uniform(-0.5, 0.5, (steps - noops, 6)), np.full((steps - noops, 1), -1.0)], axis=1
    )
    still = np.zeros((noops, 7))
    still[:, 6] = -1.0
    return np.concatenate([still, moves])  # LIBERO demos start with no-ops
