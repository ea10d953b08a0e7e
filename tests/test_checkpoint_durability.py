"""Training output and store files survive a kill or a power cut: a torn metrics line does not
block a resume, every rename is preceded by an fsync of what it renames and followed by one of
the folder holding it, and the final model is replaced whole or not at all. A resume verifies
the checkpoint it resumes from, falls back to the newest complete one of the run, and never
follows a path out of it."""

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from helpers import FAST, make_episode
from safetensors.torch import load_file

from fourdvla.data.store import EpisodeStore
from fourdvla.model import FourDVLA
from fourdvla.train import get_recipe, train
from fourdvla.train.resume import latest_checkpoint


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    store = EpisodeStore(tmp_path_factory.mktemp("durability") / "store", create=True)
    for i in range(2):
        store.write(f"ep{i}", make_episode(steps=12, seed=i, views=("agentview",)))
    return store


def recipe(steps: int):
    return get_recipe("demo-cpu").override([*FAST, f"max_steps={steps}"])


def records(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_a_torn_last_metrics_line_does_not_block_resume(store, tmp_path, caplog):
    whole = tmp_path / "whole"
    train(recipe(6), store.root, whole, progress=False)
    # The state of a run killed while logging step 5: checkpoint 3 is the latest, steps 4 and
    # half of 5 were logged after it.
    killed = tmp_path / "killed"
    train(recipe(6), store.root, killed, progress=False)
    (killed / "checkpoints" / "latest").write_text("step_0000003")
    lines = (killed / "metrics.jsonl").read_text().splitlines()
    (killed / "metrics.jsonl").write_text("\n".join(lines[:4]) + "\n" + lines[4][:17])
    with caplog.at_level("WARNING", logger="fourdvla.train.trainer"):
        train(recipe(6), store.root, killed, resume=True, progress=False)
    assert "metrics.jsonl: skipped its torn last line (17 characters)" in caplog.text
    assert [r["step"] for r in records(killed)] == [1, 2, 3, 4, 5, 6]
    np.testing.assert_allclose(
        [r["loss"] for r in records(killed)], [r["loss"] for r in records(whole)], rtol=1e-6
    )
    # A line cut anywhere but at the end is damage, not a kill: refused, naming the line.
    lines = (killed / "metrics.jsonl").read_text().splitlines()
    (killed / "metrics.jsonl").write_text("\n".join([lines[0], lines[1][:9], *lines[2:]]) + "\n")
    with pytest.raises(ValueError, match=r"metrics\.jsonl:2: not a metrics record"):
        train(recipe(6), store.root, killed, resume=True, progress=False)


class SyncLog:
    """Records, in order, each fsync (by the path of its descriptor) and each rename, then does
    the real call."""

    def __init__(self, monkeypatch):
        self.events: list[tuple[str, str]] = []
        real_fsync, real_replace = os.fsync, os.replace

        def fsync(fd):
            self.events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
            real_fsync(fd)

        def replace(src, dst, **kwargs):
            self.events.append(("rename", f"{src} -> {dst}"))
            real_replace(src, dst, **kwargs)

        monkeypatch.setattr(os, "fsync", fsync)
        monkeypatch.setattr(os, "replace", replace)

    def rename(self, src: Path, dst: Path) -> int:
        return self.events.index(("rename", f"{src} -> {dst}"))

    def synced(self, path: Path, before: int | None = None, after: int | None = None) -> bool:
        return any(
            event == ("fsync", str(path))
            and (before is None or i < before)
            and (after is None or i > after)
            for i, event in enumerate(self.events)
        )

    def check_folder_renamed(self, tmp: Path, dst: Path, files: list[str]) -> None:
        """Every file of ``tmp`` (named relative to ``dst``) and ``tmp`` itself synced before the
        rename, the parent after it."""
        at = self.rename(tmp, dst)
        assert files
        for name in files:
            assert self.synced(tmp / name, before=at), name
        assert self.synced(tmp, before=at) and self.synced(dst.parent, after=at)


def test_checkpoints_and_the_model_are_synced_around_their_renames(store, tmp_path, monkeypatch):
    log = SyncLog(monkeypatch)
    out = (tmp_path / "run").resolve()
    train(recipe(3), store.root, out, progress=False)
    checkpoints = out / "checkpoints"
    step = checkpoints / "step_0000003"
    files = [str(p.relative_to(step)) for p in step.rglob("*") if p.is_file()]
    assert "trainer_state.json" in files and "model/model.safetensors" in files
    log.check_folder_renamed(checkpoints / ".tmp_step_0000003", step, files)
    at = log.rename(checkpoints / f".latest.{os.getpid()}.tmp", checkpoints / "latest")
    assert log.synced(checkpoints / f".latest.{os.getpid()}.tmp", before=at)
    assert log.synced(checkpoints, after=at)
    model = [str(p.relative_to(out / "model")) for p in (out / "model").rglob("*") if p.is_file()]
    log.check_folder_renamed(out / ".tmp_model", out / "model", model)


def test_store_files_are_synced_around_their_renames(tmp_path, monkeypatch):
    log = SyncLog(monkeypatch)
    root = tmp_path.resolve() / "store"
    store = EpisodeStore(root, create=True)
    store.write("a", make_episode())
    store.action_statistics()
    episodes = root / "episodes"
    at = log.rename(episodes / "a.h5.partial", episodes / "a.h5")
    assert log.synced(episodes / "a.h5.partial", before=at) and log.synced(episodes, after=at)
    for name in ("store.json", "action_stats.json"):
        tmp = root / f".{name}.{os.getpid()}.tmp"
        at = log.rename(tmp, root / name)
        assert log.synced(tmp, before=at) and log.synced(root, after=at), name
    assert log.synced(root / "index.jsonl")


class Killed(BaseException):
    """A kill at that point: nothing after it runs, no handler catches it."""


def test_a_crash_while_saving_the_final_model_keeps_the_previous_one(store, tmp_path, monkeypatch):
    out = tmp_path / "run"
    train(recipe(3), store.root, out, progress=False)
    before = load_file(out / "model" / "model.safetensors")
    real_save = FourDVLA.save_pretrained

    def killed_while_saving(self, path, *args, **kwargs):
        real_save(self, path, *args, **kwargs)
        if "checkpoints" not in Path(path).parts:  # the final model: half its weights written
            weights = Path(path) / "model.safetensors"
            weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
            raise Killed

    monkeypatch.setattr(FourDVLA, "save_pretrained", killed_while_saving)
    with pytest.raises(Killed):
        train(recipe(4), store.root, out, progress=False)
    after = load_file(out / "model" / "model.safetensors")
    assert after.keys() == before.keys()
    for name, tensor in before.items():
        np.testing.assert_array_equal(after[name].numpy(), tensor.numpy(), err_msg=name)
    monkeypatch.undo()
    train(recipe(4), store.root, out, progress=False)  # the next run replaces it whole
    assert FourDVLA.from_pretrained(out / "model").config.views == ("agentview",)
    assert not (out / ".tmp_model").exists() and not (out / ".model.old").exists()


@pytest.fixture(scope="module")
def finished(store, tmp_path_factory):
    """A run of 6 steps, checkpointed at 3 and 6 (``latest`` names step 6); copy it to damage."""
    out = tmp_path_factory.mktemp("finished") / "run"
    train(recipe(6), store.root, out, progress=False)
    return out


def copy_run(finished: Path, to: Path) -> Path:
    shutil.copytree(finished, to)
    return to


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


DAMAGE = {
    "truncated model.safetensors": (
        lambda step: _truncate(step / "model.safetensors"),
        "model.safetensors: truncated",
    ),
    "truncated model/model.safetensors": (
        lambda step: _truncate(step / "model" / "model.safetensors"),
        "model/model.safetensors: truncated",
    ),
    "truncated optimizer.bin": (
        lambda step: _truncate(step / "optimizer.bin"),
        "optimizer.bin: truncated or not a torch file",
    ),
    "empty trainer_state.json": (
        lambda step: (step / "trainer_state.json").write_text(""),
        "trainer_state.json: not a JSON record",
    ),
    "latest names a deleted folder": (shutil.rmtree, "missing"),
}


@pytest.mark.parametrize("damage", DAMAGE)
def test_a_damaged_latest_checkpoint_falls_back_to_the_previous_one(
    finished, tmp_path, damage, caplog
):
    run = copy_run(finished, tmp_path / "run")
    change, reason = DAMAGE[damage]
    change(run / "checkpoints" / "step_0000006")
    with caplog.at_level("WARNING", logger="fourdvla.train.resume"):
        assert latest_checkpoint(run) == run / "checkpoints" / "step_0000003"
    assert f"skipped checkpoint {run / 'checkpoints' / 'step_0000006'}: {reason}" in caplog.text


def test_a_resume_past_a_damaged_checkpoint_and_a_torn_non_utf8_metrics_tail(
    finished, store, tmp_path, caplog
):
    run = copy_run(finished, tmp_path / "run")
    _truncate(run / "checkpoints" / "step_0000006" / "optimizer.bin")
    lines = (run / "metrics.jsonl").read_bytes().splitlines()
    torn = lines[4][:17] + "\u00b5".encode()[:1]  # cut inside a two-byte character
    (run / "metrics.jsonl").write_bytes(b"\n".join(lines[:4]) + b"\n" + torn)
    with caplog.at_level("WARNING"):
        train(recipe(6), store.root, run, resume=True, progress=False)
    assert "metrics.jsonl: skipped its torn last line (18 characters)" in caplog.text
    assert [r["step"] for r in records(run)] == [1, 2, 3, 4, 5, 6]
    np.testing.assert_allclose(
        [r["loss"] for r in records(run)], [r["loss"] for r in records(finished)], rtol=1e-6
    )


def test_a_checkpoint_outside_the_run_is_never_resumed(finished, store, tmp_path, caplog):
    other = copy_run(finished, tmp_path / "runA")
    run = copy_run(finished, tmp_path / "runB")
    checkpoints = run / "checkpoints"
    (checkpoints / "latest").write_text("../../runA/checkpoints/step_0000006")
    (checkpoints / "step_0000009").symlink_to(other / "checkpoints" / "step_0000006")
    with caplog.at_level("WARNING", logger="fourdvla.train.resume"):
        assert latest_checkpoint(run) == checkpoints / "step_0000006"  # its own newest
    assert "names '../../runA/checkpoints/step_0000006', not a checkpoint of this run" in (
        caplog.text
    )
    assert "step_0000009: leads outside the run's checkpoints/" in caplog.text
    for step in ("step_0000003", "step_0000006"):
        shutil.rmtree(checkpoints / step)
    assert latest_checkpoint(run) is None
    with pytest.raises(ValueError, match="has no complete checkpoint"):
        train(recipe(6), store.root, run, resume=True, progress=False)
