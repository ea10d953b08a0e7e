"""DROID raw conversion: stereo depth error against the renderer's truth, and episodes per minute
with 1 and 2 worker processes, side by side in one run.

Episodes in DROID's raw layout are rendered once in LIBERO (``fourdvla.synthetic_droid``: two
exterior ZED 2-style pairs and a wrist ZED mini-style pair at 448 x 252 per eye, the paper's
frame size, libero_spatial tasks 0-3, init states 0-1), then converted twice with the default
settings (the paper's preprocessing, SGBM depth, improved calibration files), one episode per
shard so both workers have work. The depth error is over every frame of every episode, on the
pixels valid in both the stereo estimate and the truth.

    python benchmarks/droid_convert.py --out benchmarks/results/droid_convert.json
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import harness
import numpy as np

CAMERAS = {"exterior_1": "21000001", "exterior_2": "21000002", "wrist": "13000003"}


def render(raw: Path, episodes: int, steps: int) -> list[Path]:
    from fourdvla.synthetic_droid import DroidLayoutEpisode, DroidLayoutWriter

    folders = []
    for task in range(4):
        config = DroidLayoutEpisode(task=task, stride=2, max_steps=steps)
        writer = DroidLayoutWriter(config)
        try:
            for init in range(2):
                if len(folders) == episodes:
                    break
                writer.config = DroidLayoutEpisode(
                    task=task, init_state=init, stride=2, max_steps=steps
                )
                folder = raw / "SIM" / "success" / f"task{task}" / f"init{init}"
                folders.append(writer.write(folder, raw.parent / "calibration"))
        finally:
            writer.close()
    return folders


def depth_errors(folders: list[Path]) -> dict:
    import av

    from fourdvla.data.droid import DroidConversion
    from fourdvla.data.stereo import stereo_depth
    from fourdvla.synthetic_droid import EXTERIOR_BASELINE, WRIST_BASELINE

    config = DroidConversion()
    result = {}
    for camera, serial in CAMERAS.items():
        matcher = config.wrist_stereo if camera == "wrist" else config.exterior_stereo
        baseline = WRIST_BASELINE if camera == "wrist" else EXTERIOR_BASELINE
        errors, valid, truth_px, seconds = [], 0, 0, []
        for folder in folders:
            truth = np.load(folder / "fourdvla_truth.npz")
            video = folder / "recordings" / "MP4" / f"{serial}-stereo.mp4"
            frames = [f.to_ndarray(format="rgb24") for f in av.open(str(video)).decode(video=0)]
            for i, frame in enumerate(frames):
                half = frame.shape[1] // 2
                fx = truth[f"{serial}_K"][i][0, 0]
                tick = time.perf_counter()
                est = stereo_depth(frame[:, :half], frame[:, half:], fx, baseline, matcher)
                seconds.append(time.perf_counter() - tick)
                true = truth[f"{serial}_depth"][i]
                has_truth = true > 0
                both = has_truth & (est > 0)
                errors.append(np.abs(est[both] - true[both]))
                valid += int(both.sum())
                truth_px += int(has_truth.sum())
        err = np.concatenate(errors)
        result[camera] = {
            "median_m": round(float(np.median(err)), 4),
            "p90_m": round(float(np.percentile(err, 90)), 4),
            "valid_fraction": round(valid / truth_px, 3),
            "min_depth_m": matcher.min_depth,
            "max_depth_m": matcher.max_depth,
            "ms_per_pair": round(1e3 * float(np.median(seconds)), 1),
        }
    return result


def main() -> None:
    parser = harness.parser(__doc__)
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--steps", type=int, default=24, help="rendered states per episode")
    parser.add_argument(
        "--repeat", type=int, default=4, help="convert each rendered episode this many times"
    )
    parser.add_argument("--work", default="outputs/bench_droid", help="scratch folder")
    args = parser.parse_args()

    from fourdvla.data.droid import DroidConversion, convert_droid

    work = Path(args.work)
    raw = work / "raw"
    if not (work / "rendered.json").exists():
        shutil.rmtree(work, ignore_errors=True)
        tick = time.perf_counter()
        folders = render(raw, args.episodes, args.steps)
        (work / "rendered.json").write_text(json.dumps([str(f) for f in folders]))
        print(f"rendered {len(folders)} episodes in {time.perf_counter() - tick:.0f} s")
    folders = [Path(f) for f in json.loads((work / "rendered.json").read_text())]
    errors = depth_errors(folders)
    for camera, e in errors.items():
        print(
            f"stereo depth {camera:>10}: median {e['median_m'] * 100:.1f} cm, "
            f"p90 {e['p90_m'] * 100:.1f} cm, valid {e['valid_fraction']:.1%}, "
            f"{e['ms_per_pair']:.0f} ms per pair"
        )

    # Rendering costs far more than converting: convert links to the rendered episodes, so the
    # workers' start-up is spread over enough episodes to measure the steady rate.
    sources = work / "sources"
    shutil.rmtree(sources, ignore_errors=True)
    for copy in range(args.repeat):
        for folder in folders:
            link = sources / f"copy{copy}" / folder.relative_to(raw)
            link.parent.mkdir(parents=True, exist_ok=True)
            link.symlink_to(folder.resolve(), target_is_directory=True)
    count = args.repeat * len(folders)
    rates = {}
    for workers in (1, 2):
        out = work / f"converted_{workers}"
        shutil.rmtree(out, ignore_errors=True)
        tick = time.perf_counter()
        report = convert_droid(
            sources,
            out,
            DroidConversion(),
            work / "calibration",
            workers=workers,
            episodes_per_shard=1,
            progress=False,
        )
        seconds = time.perf_counter() - tick
        assert report["written"] == count, report["reasons"]
        rates[workers] = {
            "seconds": round(seconds, 1),
            "episodes_per_min": round(60 * count / seconds, 1),
        }
        print(
            f"{workers} worker(s): {count} episodes in {seconds:.1f} s = "
            f"{rates[workers]['episodes_per_min']:.1f} episodes/min"
        )
    frames = sum(r.get("frames_recorded", 0) for r in report["rows"])
    result = {
        "episodes": len(folders),
        "episodes_converted": count,
        "frames_per_episode": frames / count,
        "image_size_per_eye": [252, 448],
        "stereo_depth_error": errors,
        "conversion": rates,
        "speedup_2_workers": round(rates[2]["episodes_per_min"] / rates[1]["episodes_per_min"], 2),
        "machine": "2 CPU cores, no GPU",
    }
    print(f"2 workers / 1 worker: {result['speedup_2_workers']:.2f}x")
    harness.write(args.out, args, result)


if __name__ == "__main__":
    main()
