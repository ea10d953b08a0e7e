"""Where a LIBERO render's time goes on this machine (software GL), and what each render mode
saves, measured side by side in one run.

1. ``LiberoEnv.camera`` (one 128 x 128 RGB-D camera, libero_spatial task 0) in the three render
   modes, taking turns: the whole call, and within it MuJoCo's scene update, the draw
   (``mjr_render``), the read-back and the rest (depth conversion, K, poses).
2. What the draw draws (triangles, lights, reflective surfaces, shadow-casting lights) and the
   cost of each part, toggled in one scene: the mirror pass of reflections, the skybox, the
   lights (diagnostic only: no mode drops them), the second half of the geoms.
3. The fast mode's draw with llvmpipe's rasteriser on 1 and on 2 threads (``LP_NUM_THREADS``,
   read when the GL context starts, so each in its own process).
4. What the reflections do to depth: the share of the view's pixels whose depth in the
   ``no-msaa`` mode (reflections on) differs by more than 1 cm from the fast mode's, whose
   depth is the ray cast's (``tests/test_render_mode.py``), at init states 0-4.

    python benchmarks/render_profile.py --out benchmarks/results/render_profile.json
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import harness
import numpy as np

SIZE = 128
CAMERA = "agentview"


def make_env(mode: str):
    from fourdvla.sim import LiberoEnv
    from fourdvla.sim.env import RENDER_MODES

    antialias, reflections = RENDER_MODES[mode]
    env = LiberoEnv(
        "libero_spatial",
        0,
        cameras=(CAMERA,),
        height=SIZE,
        width=SIZE,
        hard_reset=False,
        antialias=antialias,
        reflections=reflections,
    )
    env.reset(0)
    return env


def draw_parts(env) -> dict[str, float]:
    """Seconds of the scene update, the draw and the read-back of one render (as
    ``LiberoEnv.camera`` renders it, less the depth conversion and calibration)."""
    import mujoco

    env.camera(CAMERA)  # applies the mode's settings to the render context
    sim, context = env.sim, env.sim._render_context_offscreen
    model, data = sim.model._model, sim.data._data
    context.cam.type, context.cam.fixedcamid = (
        mujoco.mjtCamera.mjCAMERA_FIXED,
        model.camera(CAMERA).id,
    )
    viewport = mujoco.MjrRect(0, 0, SIZE, SIZE)
    rgb, depth = np.empty((SIZE, SIZE, 3), np.uint8), np.empty((SIZE, SIZE), np.float32)
    t0 = time.perf_counter()
    mujoco.mjv_updateScene(
        model,
        data,
        context.vopt,
        context.pert,
        context.cam,
        mujoco.mjtCatBit.mjCAT_ALL,
        context.scn,
    )
    t1 = time.perf_counter()
    mujoco.mjr_render(viewport, context.scn, context.con)
    t2 = time.perf_counter()
    mujoco.mjr_readPixels(rgb, depth, viewport, context.con)
    t3 = time.perf_counter()
    return {"update": t1 - t0, "draw": t2 - t1, "read": t3 - t2}


def modes(rounds: int) -> dict:
    from fourdvla.sim.env import RENDER_MODES

    envs = {mode: make_env(mode) for mode in RENDER_MODES}
    total = harness.paired({m: (lambda e=e: e.camera(CAMERA)) for m, e in envs.items()}, rounds)
    parts = {m: {"update": [], "draw": [], "read": []} for m in envs}
    for _ in range(rounds):
        for mode, env in envs.items():
            for key, seconds in draw_parts(env).items():
                parts[mode][key].append(seconds)
    out = {}
    for mode in envs:
        row = {"camera_ms": harness.median_ms(total[mode])}
        row |= {f"{k}_ms": harness.median_ms(v) for k, v in parts[mode].items()}
        row["rest_ms"] = row["camera_ms"] - row["update_ms"] - row["draw_ms"] - row["read_ms"]
        out[mode] = row
    for env in envs.values():
        env.close()
    return out


def scene_costs(rounds: int) -> dict:
    """The fast mode's scene, and the draw's cost with parts of it toggled."""
    import mujoco

    env = make_env("no-msaa")  # multisampling's cost is the mode table's (it is the model's)
    model = env.sim.model._model
    context = env.sim._render_context_offscreen
    env.camera(CAMERA)
    scene = context.scn
    faces = [
        int(model.mesh_facenum[scene.geoms[i].dataid // 2])
        for i in range(scene.ngeom)
        if scene.geoms[i].type == mujoco.mjtGeom.mjGEOM_MESH and scene.geoms[i].dataid >= 0
    ]
    visible = [g for g in range(model.ngeom) if context.vopt.geomgroup[model.geom_group[g]]]
    reflective = [
        g
        for g in visible
        if model.geom_matid[g] >= 0 and model.mat_reflectance[model.geom_matid[g]] > 0
    ]
    facts = {
        "geoms_drawn": int(scene.ngeom),
        "mesh_triangles_drawn": int(sum(faces)),
        "largest_meshes_triangles": sorted(faces)[-5:],
        "lights": int(model.nlight),
        "shadow_casting_lights": int(sum(model.light_castshadow)),
        "shadow_map_size": int(model.vis.quality.shadowsize),
        "reflective_geoms": len(reflective),
        "offscreen_buffer": [int(context.con.offWidth), int(context.con.offHeight)],
    }
    flags = mujoco.mjtRndFlag
    half = scene.ngeom // 2

    def draw(reflection=1, skybox=1, lights=True, geoms=None):
        def call():
            context.cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
            context.cam.fixedcamid = model.camera(CAMERA).id
            mujoco.mjv_updateScene(
                model, env.sim.data._data, context.vopt, context.pert, context.cam,
                mujoco.mjtCatBit.mjCAT_ALL, scene,
            )  # fmt: skip
            scene.flags[flags.mjRND_REFLECTION] = reflection
            scene.flags[flags.mjRND_SKYBOX] = skybox
            if not lights:
                scene.nlight = 0
            if geoms is not None:
                scene.ngeom = geoms
            mujoco.mjr_render(mujoco.MjrRect(0, 0, SIZE, SIZE), scene, context.con)

        return call

    variants = {
        "as LIBERO draws it (no multisampling)": draw(),
        "without the reflections' mirror pass": draw(reflection=0),
        "without the skybox": draw(skybox=0),
        "without reflections and skybox": draw(reflection=0, skybox=0),
        "without reflections, no lights (diagnostic)": draw(reflection=0, lights=False),
        f"without reflections, first {half} geoms only (diagnostic)": draw(
            reflection=0, geoms=half
        ),
    }
    times = harness.paired(variants, rounds)
    scene.flags[flags.mjRND_REFLECTION], scene.flags[flags.mjRND_SKYBOX] = 1, 1
    env.close()
    return {"scene": facts, "draw_ms": {k: harness.median_ms(v) for k, v in times.items()}}


def threads(rounds: int) -> dict:
    """The fast mode's draw in a fresh process per llvmpipe thread count."""
    out = {}
    for n in (1, 2):
        code = (
            "import json, sys; sys.path.insert(0, 'benchmarks'); import render_profile as r; "
            f"env = r.make_env('fast'); import statistics; "
            f"t = [r.draw_parts(env)['draw'] for _ in range({rounds})]; "
            "print(json.dumps(1e3 * statistics.median(t)))"
        )
        env = {**os.environ, "LP_NUM_THREADS": str(n)}
        done = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
        )
        out[str(n)] = json.loads(done.stdout.strip().splitlines()[-1])
    return out


def mirrored_depth(states=range(5)) -> dict[str, float]:
    """Per init state, the % of pixels whose depth with reflections is off by over 1 cm."""
    envs = {mode: make_env(mode) for mode in ("no-msaa", "fast")}
    out = {}
    for state in states:
        depth = {m: env.reset(state)["cameras"][CAMERA]["depth"] for m, env in envs.items()}
        out[str(state)] = 100 * float((np.abs(depth["no-msaa"] - depth["fast"]) > 0.01).mean())
    for env in envs.values():
        env.close()
    return out


def main() -> None:
    p = harness.parser(__doc__)
    p.add_argument("--rounds", type=int, default=20, help="renders of each alternative")
    args = p.parse_args()
    by_mode = modes(args.rounds)
    print(f"one {SIZE} x {SIZE} RGB-D camera, ms (median of {args.rounds}, modes taking turns)")
    print(
        f"{'mode':>8} | {'camera()':>8} | {'update':>6} | {'draw':>6} | {'read':>5} | {'rest':>5}"
    )
    for mode, r in by_mode.items():
        print(
            f"{mode:>8} | {r['camera_ms']:8.1f} | {r['update_ms']:6.2f} | {r['draw_ms']:6.1f} | "
            f"{r['read_ms']:5.1f} | {r['rest_ms']:5.1f}"
        )
    scene = scene_costs(args.rounds)
    print("\nthe scene:", json.dumps(scene["scene"]))
    print("the draw, ms, parts toggled (taking turns):")
    base = scene["draw_ms"]["as LIBERO draws it (no multisampling)"]
    for name, ms in scene["draw_ms"].items():
        print(f"  {name:<58} {ms:6.1f}  ({ms / base:.2f}x)")
    by_threads = threads(args.rounds)
    print("fast mode draw by llvmpipe threads, ms:", json.dumps(by_threads))
    mirrored = mirrored_depth()
    print("% of pixels whose depth the reflections move by over 1 cm, by init state:", mirrored)
    harness.write(
        args.out,
        args,
        {"modes": by_mode, "scene": scene, "llvmpipe_threads": by_threads, "mirrored": mirrored},
    )


if __name__ == "__main__":
    main()
