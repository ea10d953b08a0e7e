"""Checkpoints by Hub repository id, the model card, and push_to_hub.

Nothing here reaches the Hub. Loading reads a Hugging Face cache each test fills in its own
folder, laid out as huggingface_hub lays it out, with HF_HUB_OFFLINE=1 and HF_HUB_CACHE set.
push_to_hub runs huggingface_hub's real upload over HTTP against a small server on the loopback
that speaks the part of the Hub's API an upload uses (``HubUploadAPI``).
"""

import base64
import dataclasses
import hashlib
import importlib
import json
import os
import re
import threading
from contextlib import contextmanager
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import unquote, urlparse

import numpy as np
import pytest
import torch
from helpers import SMALL, randomise_spatial_embedding, small_model
from huggingface_hub import ModelCard, constants
from transformers import InternVLConfig, InternVLForConditionalGeneration

from fourdvla.cli import main
from fourdvla.model import BACKBONES, FourDVLA, FourDVLAProcessor
from fourdvla.model.hub import resolve_checkpoint
from fourdvla.model.tokenizer import build_offline_tokenizer
from fourdvla.normalize import ActionNormalizer, ActionStatistics
from fourdvla.policy import FourDVLAPolicy
from fourdvla.train.plan import measure
from fourdvla.train.recipes import get_recipe
from fourdvla.train.trainer import build_model

REPO = "org/tiny-4dvla"
INTERNVL = "OpenGVLab/InternVL2_5-1B-MPO-hf"  # a tiny random InternVL under the real name
COMMIT_A = hashlib.sha1(b"first").hexdigest()
COMMIT_B = hashlib.sha1(b"second").hexdigest()


def _reload_hub_constants(**env) -> None:
    # huggingface_hub reads HF_HUB_OFFLINE and HF_HUB_CACHE when it is imported; reloading its
    # constants makes it read them as a process started with this environment would.
    for name, value in env.items():
        if value is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = value
    importlib.reload(constants)


@contextmanager
def offline(cache: Path):
    """HF_HUB_OFFLINE=1 and HF_HUB_CACHE=``cache`` while inside."""
    saved = {name: os.environ.get(name) for name in ("HF_HUB_OFFLINE", "HF_HUB_CACHE")}
    _reload_hub_constants(HF_HUB_OFFLINE="1", HF_HUB_CACHE=str(cache))
    try:
        yield cache
    finally:
        _reload_hub_constants(**saved)


@pytest.fixture
def offline_cache(tmp_path):
    """An empty Hugging Face cache, with HF_HUB_OFFLINE=1 and HF_HUB_CACHE pointing at it."""
    with offline(tmp_path / "hf_cache") as cache:
        yield cache


def cache_snapshot(cache: Path, repo_id: str, folder: Path, commit: str, refs=("main",)) -> Path:
    """Put ``folder``'s files into ``cache`` as huggingface_hub's download does: each file's
    bytes once under ``blobs/`` (named by their hash), the snapshot of ``commit`` a tree of
    relative symlinks to them, and each ref (branch or tag) a file holding the commit."""
    repo = cache / ("models--" + repo_id.replace("/", "--"))
    snapshot = repo / "snapshots" / commit
    for file in sorted(p for p in folder.rglob("*") if p.is_file()):
        data = file.read_bytes()
        blob = repo / "blobs" / hashlib.sha256(data).hexdigest()
        blob.parent.mkdir(parents=True, exist_ok=True)
        blob.write_bytes(data)
        link = snapshot / file.relative_to(folder)
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(os.path.relpath(blob, link.parent))
    for ref in refs:
        (repo / "refs").mkdir(parents=True, exist_ok=True)
        (repo / "refs" / ref).write_text(commit)
    return snapshot


def stats_normalizer(seed: int = 0) -> ActionNormalizer:
    actions = np.random.default_rng(seed).normal(0.0, [0.02] * 3 + [0.1] * 3 + [0.5], (200, 7))
    return ActionNormalizer("bounds_q99", ActionStatistics.from_actions(actions))


def saved_model(folder: Path, seed: int = 0, **overrides) -> FourDVLA:
    model = small_model(seed=seed, normalizer=stats_normalizer(seed), **overrides)
    randomise_spatial_embedding(model, seed)
    model.save_pretrained(folder)
    return model


def assert_same_weights(a: FourDVLA, b: FourDVLA) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert list(sa) == list(sb)
    for name in sa:
        assert torch.equal(sa[name], sb[name]), name


# ------------------------------------------------------------------------------ loading by id


def test_from_pretrained_by_repo_id_reads_the_offline_cache(offline_cache, tmp_path):
    model = saved_model(tmp_path / "ckpt")
    snapshot = cache_snapshot(offline_cache, REPO, tmp_path / "ckpt", COMMIT_A)

    assert resolve_checkpoint(REPO) == snapshot
    loaded = FourDVLA.from_pretrained(REPO)
    assert_same_weights(model, loaded)
    assert loaded.processor.normalizer == model.processor.normalizer
    assert loaded.config == model.config.replace(internvl=loaded.config.internvl)
    # cache_dir names another cache explicitly: the same snapshot from there.
    other = tmp_path / "elsewhere"
    cache_snapshot(other, REPO, tmp_path / "ckpt", COMMIT_B)
    assert (
        resolve_checkpoint(REPO, cache_dir=other)
        == other / snapshot.relative_to(offline_cache).parent / COMMIT_B
    )


def test_revisions_select_their_snapshot(offline_cache, tmp_path):
    first = saved_model(tmp_path / "a", seed=0)
    second = saved_model(tmp_path / "b", seed=1)
    assert not torch.equal(first.action_query, second.action_query)
    cache_snapshot(offline_cache, REPO, tmp_path / "a", COMMIT_A, refs=("v1",))
    cache_snapshot(offline_cache, REPO, tmp_path / "b", COMMIT_B, refs=("main",))

    assert_same_weights(FourDVLA.from_pretrained(REPO), second)  # main
    assert_same_weights(FourDVLA.from_pretrained(REPO, revision="v1"), first)  # a tag
    assert_same_weights(FourDVLA.from_pretrained(REPO, revision=COMMIT_A), first)  # a commit
    with pytest.raises(FileNotFoundError, match="revision 'v2'") as error:
        FourDVLA.from_pretrained(REPO, revision="v2")
    assert str(offline_cache) in str(error.value)


def test_a_local_folder_wins_over_the_cache(offline_cache, tmp_path, monkeypatch):
    cached = saved_model(tmp_path / "cached", seed=1)
    cache_snapshot(offline_cache, REPO, tmp_path / "cached", COMMIT_A)
    monkeypatch.chdir(tmp_path)
    local = saved_model(tmp_path / REPO, seed=2)  # a folder ./org/tiny-4dvla

    loaded = FourDVLA.from_pretrained(REPO)
    assert_same_weights(loaded, local)
    assert not torch.equal(loaded.action_query, cached.action_query)
    with pytest.raises(ValueError, match="local path"):
        FourDVLA.from_pretrained(REPO, revision="main")


def test_a_repo_missing_from_the_offline_cache_is_a_clear_error(offline_cache, tmp_path):
    for load in (FourDVLA.from_pretrained, FourDVLA.from_internvl, FourDVLAPolicy.from_pretrained):
        with pytest.raises(FileNotFoundError) as error:
            load("org/absent")
        message = str(error.value)
        assert message.startswith("checkpoint: no such folder 'org/absent', and revision")
        assert f"not in the Hugging Face cache {offline_cache}" in message
        assert "HF_HUB_OFFLINE is set" in message
    assert not offline_cache.exists()  # nothing was downloaded into it
    # A path that cannot be a repository id is a local path: no such folder, before the Hub.
    for name in (tmp_path / "absent", f"{tmp_path}/org/absent", "./absent", "~/absent/model"):
        with pytest.raises(FileNotFoundError, match=r"checkpoint: .*absent.*: no such folder$"):
            FourDVLA.from_pretrained(name)
    (tmp_path / "file").write_text("")
    with pytest.raises(FileNotFoundError, match=r"file: is not a folder"):
        FourDVLA.from_pretrained(tmp_path / "file")
    # A folder that lacks a checkpoint's files: the folder's own error.
    with pytest.raises(ValueError, match=r"missing config\.json"):
        FourDVLA.from_pretrained(tmp_path)


def test_processor_and_policy_by_repo_id(offline_cache, tmp_path, episode):
    model = saved_model(tmp_path / "ckpt", views=("agentview", "wrist"))
    cache_snapshot(offline_cache, REPO, tmp_path / "ckpt", COMMIT_A)

    processor = FourDVLAProcessor.from_pretrained(REPO)  # the config from the checkpoint
    assert processor.config == model.config.replace(internvl=processor.config.internvl)
    assert processor.normalizer == model.processor.normalizer
    instruction = "put the bowl on the plate"
    assert torch.equal(
        processor.prompt_ids(instruction, 2), model.processor.prompt_ids(instruction, 2)
    )

    policy = FourDVLAPolicy.from_pretrained(REPO, cache_history=False)
    reference = FourDVLAPolicy(model, cache_history=False)
    for t in range(3):
        np.testing.assert_array_equal(policy.step(episode[t]), reference.step(episode[t]))


def tiny_internvl(folder: Path) -> InternVLForConditionalGeneration:
    """A random tiny InternVL in transformers format with its tokenizer, as the -hf repos are."""
    tokenizer = build_offline_tokenizer()
    internvl = json.loads(json.dumps(BACKBONES["tiny"]))
    internvl["text_config"]["vocab_size"] = len(tokenizer)
    internvl["image_token_id"] = tokenizer.convert_tokens_to_ids("<IMG_CONTEXT>")
    torch.manual_seed(3)
    reference = InternVLForConditionalGeneration(InternVLConfig(**internvl))
    reference.save_pretrained(folder)
    tokenizer.save_pretrained(folder)
    return reference


def test_from_internvl_by_repo_id(offline_cache, tmp_path):
    reference = tiny_internvl(tmp_path / "internvl")
    cache_snapshot(offline_cache, INTERNVL, tmp_path / "internvl", COMMIT_A)

    model = FourDVLA.from_internvl(INTERNVL, dtype=torch.float32, **SMALL)
    for part in ("vision_tower", "language_model", "multi_modal_projector"):
        expected = getattr(reference.model, part).state_dict()
        got = getattr(model.vlm, part).state_dict()
        assert list(got) == list(expected)
        for name, tensor in expected.items():
            assert torch.equal(got[name], tensor), f"{part}.{name}"
    assert model.config.backbone == INTERNVL
    model.save_pretrained(tmp_path / "ckpt")
    card = ModelCard.load(tmp_path / "ckpt" / "README.md")
    assert card.data.base_model == INTERNVL  # the Hub's model tree links the backbone
    # A local InternVL folder is named by its absolute path, never taken for a repository.
    local = FourDVLA.from_internvl(tmp_path / "internvl", dtype=torch.float32, **SMALL)
    assert local.config.backbone == str((tmp_path / "internvl").resolve())


def test_a_recipe_starts_from_an_internvl_repo_id(offline_cache, tmp_path):
    reference = tiny_internvl(tmp_path / "internvl")
    cache_snapshot(offline_cache, INTERNVL, tmp_path / "internvl", COMMIT_A)

    recipe = dataclasses.replace(get_recipe("demo-cpu"), init_from=INTERNVL)
    model = build_model(recipe)
    assert model.config.backbone == INTERNVL
    expected = reference.model.language_model.state_dict()
    for name, tensor in model.vlm.language_model.state_dict().items():
        assert torch.equal(tensor, expected[name]), name
    # The memory plan reads the same repository's config from the cache.
    assert measure(recipe).parameters == sum(p.numel() for p in model.parameters())


# ---------------------------------------------------------------------------------- the card


def card_table(text: str, heading: str) -> list[list[str]]:
    """The rows (cells stripped) of the first table after ``## heading``, header row first."""
    section = text.split(f"## {heading}\n", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("|")]
    return [
        [cell.strip() for cell in row.strip("|").split("|")] for row in rows if "---" not in row
    ]


def test_the_card_states_the_models_conventions_and_statistics(tmp_path):
    model = saved_model(
        tmp_path / "ckpt",
        views=("agentview", "wrist"),
        chunk=4,
        sampler="uniform",
        temporal="additive",
        crop_area=0.9,
    )
    card = ModelCard.load(tmp_path / "ckpt" / "README.md")
    text = card.content
    assert card.data.library_name == "fourdvla"
    assert card.data.pipeline_tag == "robotics"
    assert "robotics" in card.data.tags
    assert card.data.license is None and card.data.base_model is None  # not known: not claimed

    # Every config field, as config.json has it.
    table = {
        row[0].strip("`"): json.loads(row[1].strip("`"))
        for row in card_table(text, "Configuration")[1:]
    }
    saved = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert table == {k: v for k, v in saved.items() if k != "internvl"}

    # The statistics, to the 6 significant digits the card prints.
    rows = card_table(text, "Action statistics")
    assert rows[0] == ["dimension", "q01", "q99", "mean", "std", "min", "max"]
    stats = model.processor.normalizer.stats
    for i, row in enumerate(rows[1:]):
        for column, cell in zip(rows[0][1:], row[1:], strict=True):
            assert float(cell) == pytest.approx(getattr(stats, column)[i], rel=5e-6, abs=1e-12)
    assert f"Statistics of {stats.count} training actions" in text

    # The architecture's sizes are the backbone's.
    arch = {row[0]: row[1] for row in card_table(text, "Architecture")[1:]}
    vision, lm = model.vlm.config.vision_config, model.vlm.config.text_config
    assert (
        f"{vision.num_hidden_layers} layers, width {vision.hidden_size}"
        in arch["vision tower (InternViT)"]
    )
    assert f"{lm.num_hidden_layers} layers, width {lm.hidden_size}" in arch["language model"]
    total = float(re.search(r"total ([\d.]+) M", arch["parameters"]).group(1))
    assert total == pytest.approx(sum(p.numel() for p in model.parameters()) / 1e6, abs=0.005)

    # Actions, frames and calibration as docs/conventions.md states them.
    history = {row[0]: row[1] for row in card_table(text, "History")[1:]}
    assert history["window n"].startswith("6 frames") and history["k"].startswith("3 frames")
    assert history["sampler"].startswith("`uniform`") and history["temporal code"].startswith(
        "`additive`"
    )
    assert "a chunk of **4**" in text and "returns (4, 7)" in text
    assert "0 = open, 1 = closed" in text
    assert "OpenCV axes, x to the image right, y to the image bottom, z forward" in text
    assert "p_base = R p_cam + T" in text
    assert "metric z-depth in **metres**" in text
    assert "views `agentview`, `wrist`" in text
    assert "centre-cropped to 0.9 of its area, resized to 112 x 112" in text
    assert "not recorded in this checkpoint: the training data's `action_rotation`" in text


def test_the_card_states_what_the_caller_knows(tmp_path):
    model = small_model(normalizer=ActionNormalizer("droid_scale"), sampler="single")
    model.save_pretrained(
        tmp_path / "ckpt",
        repo_id=REPO,
        license="apache-2.0",
        action_rotation="euler_xyz",
        action_units="metres and radians",
    )
    card = ModelCard.load(tmp_path / "ckpt" / "README.md")
    assert card.data.license == "apache-2.0"
    assert f'FourDVLAPolicy.from_pretrained("{REPO}")' in card.content
    assert "parametrisation: `euler_xyz`, extrinsic xyz Euler angles" in card.content
    assert "units: metres and radians." in card.content
    scales = {
        row[0].strip("`"): float(row[1])
        for row in card_table(card.content, "Action statistics")[1:]
    }
    assert scales == dict(
        zip(
            ("dx", "dy", "dz", "droll", "dpitch", "dyaw"),
            model.processor.normalizer.scale,
            strict=True,
        )
    )
    assert "window n" not in card.content  # a single-frame model has no history
    small_model().save_pretrained(tmp_path / "plain")
    assert "in normalised units" in (tmp_path / "plain" / "README.md").read_text()
    with pytest.raises(ValueError, match="action_rotation"):
        model.save_pretrained(tmp_path / "bad", action_rotation="quaternion")


# ------------------------------------------------------------------------------ push_to_hub


class HubUploadAPI(BaseHTTPRequestHandler):
    """The requests huggingface_hub's ``create_repo``, ``create_branch`` and ``upload_folder``
    send to the Hub, answered as the Hub answers them, and recorded: repositories, branches,
    card validations and commits with their files. Every file is asked to come inline in the
    commit ("regular" upload mode), so the Hub's large-file (LFS / Xet) transfer is not
    exercised here."""

    def log_message(self, *args):  # quiet
        pass

    def do_POST(self):
        hub = self.server.hub
        body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
        path = unquote(urlparse(self.path).path)
        hub["auth"].add(self.headers.get("Authorization"))
        if path == "/api/repos/create":
            hub["created"].append(json.loads(body))
            payload = json.loads(body)
            return self._reply({"url": f"{hub['url']}/{payload['organization']}/{payload['name']}"})
        if path == "/api/validate-yaml":
            hub["validated"].append(json.loads(body)["content"])
            return self._reply({"errors": [], "warnings": []})
        match = re.fullmatch(r"/api/models/([^/]+/[^/]+)/(preupload|branch|commit)/(.+)", path)
        if match is None:
            hub["unknown"].append(("POST", path))
            return self._reply({"error": "not found"}, 404)
        repo, action, revision = match.groups()
        if action == "preupload":
            files = json.loads(body)["files"]
            modes = [
                {"path": f["path"], "uploadMode": "regular", "shouldIgnore": False} for f in files
            ]
            return self._reply({"files": modes})
        if action == "branch":
            hub["branches"].append((repo, revision))
            return self._reply({})
        items = [json.loads(line) for line in body.splitlines() if line.strip()]
        oid = hashlib.sha1(body).hexdigest()
        hub["commits"].append(
            {
                "repo": repo,
                "revision": revision,
                "summary": items[0]["value"]["summary"],
                "files": {
                    item["value"]["path"]: base64.b64decode(item["value"]["content"])
                    for item in items[1:]
                    if item["key"] == "file"
                },
                "other": [item["key"] for item in items[1:] if item["key"] != "file"],
                "oid": oid,
            }
        )
        return self._reply({"commitUrl": f"{hub['url']}/{repo}/commit/{oid}", "commitOid": oid})

    def do_GET(self):
        self.server.hub["unknown"].append(("GET", self.path))
        self._reply({"error": "not found"}, 404)

    def _reply(self, payload: dict, status: int = 200):
        data = json.dumps(payload).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)


@pytest.fixture
def hub_api():
    server = ThreadingHTTPServer(("127.0.0.1", 0), HubUploadAPI)
    url = f"http://127.0.0.1:{server.server_address[1]}"
    server.hub = {
        "url": url,
        "auth": set(),
        "created": [],
        "validated": [],
        "branches": [],
        "commits": [],
        "unknown": [],
    }
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield server.hub
    finally:
        server.shutdown()
        server.server_close()


def test_push_to_hub_commits_the_saved_folder(hub_api, tmp_path):
    model = small_model(seed=4, normalizer=stats_normalizer())
    randomise_spatial_embedding(model, 4)
    facts = {"license": "apache-2.0", "action_rotation": "rotvec"}
    info = model.push_to_hub(
        REPO,
        token="hf_test",
        endpoint=hub_api["url"],
        private=True,
        commit_message="tiny 4D-VLA",
        **facts,
    )

    assert hub_api["unknown"] == []
    assert hub_api["auth"] == {"Bearer hf_test"}
    assert hub_api["created"] == [
        {"name": "tiny-4dvla", "organization": "org", "visibility": "private"}
    ]
    [commit] = hub_api["commits"]
    assert (commit["repo"], commit["revision"], commit["summary"]) == (REPO, "main", "tiny 4D-VLA")
    assert commit["other"] == [] and info.oid == commit["oid"]
    # Exactly the save_pretrained folder, byte for byte, its card naming the repository.
    model.save_pretrained(tmp_path / "saved", repo_id=REPO, **facts)
    saved = {p.name: p.read_bytes() for p in (tmp_path / "saved").iterdir()}
    assert commit["files"] == saved
    card = commit["files"]["README.md"].decode()
    assert f'from_pretrained("{REPO}")' in card and "license: apache-2.0" in card
    assert hub_api["validated"] == [card]  # the Hub checks a card's metadata before the commit

    # What was pushed loads back by repository id from a cache holding that commit.
    (tmp_path / "pulled").mkdir()
    for name, data in commit["files"].items():
        (tmp_path / "pulled" / name).write_bytes(data)
    with offline(tmp_path / "cache") as cache:
        cache_snapshot(cache, REPO, tmp_path / "pulled", commit["oid"])
        assert_same_weights(FourDVLA.from_pretrained(REPO), model)


def test_push_to_hub_on_a_branch(hub_api):
    small_model().push_to_hub(REPO, token="hf_test", endpoint=hub_api["url"], branch="dev")
    assert hub_api["branches"] == [(REPO, "dev")]
    assert [c["revision"] for c in hub_api["commits"]] == ["dev"]
    assert hub_api["unknown"] == []


@pytest.mark.parametrize("command", ["serve", "eval"])
def test_serve_and_eval_take_a_revision(offline_cache, tmp_path, capsys, command):
    """--revision reaches the Hub lookup: a tag the cache lacks is named in the error, before
    any server or simulator starts."""
    saved_model(tmp_path / "a")
    cache_snapshot(offline_cache, REPO, tmp_path / "a", COMMIT_A, refs=("v1",))
    argv = ["eval", "libero", REPO, "--out", str(tmp_path / "out")] if command == "eval" else []
    argv = argv or ["serve", REPO, "--port", "0"]
    assert main([*argv, "--revision", "v2"]) == 2
    assert "revision 'v2'" in capsys.readouterr().err
    if command == "serve":  # and a local folder refuses one
        assert main(["serve", str(tmp_path / "a"), "--revision", "v1"]) == 2
        assert "is for a Hub repository" in capsys.readouterr().err


def test_evaluate_libero_takes_a_repo_id(offline_cache, tmp_path):
    """The library's evaluation, not only the command line, loads a Hub id's cached snapshot and
    names that snapshot's weights."""
    pytest.importorskip("libero.libero", reason="needs the sim extra")
    from fourdvla.eval import EvalSettings, evaluate_libero
    from fourdvla.eval.runner import checkpoint_hash

    saved_model(tmp_path / "ckpt", views=("agentview",))
    snapshot = cache_snapshot(offline_cache, REPO, tmp_path / "ckpt", COMMIT_A)
    settings = EvalSettings(REPO, tmp_path / "eval", height=64, width=64, max_steps=2)
    info = evaluate_libero(settings, tasks=[0], init_states=[0], seeds=[0], progress=False)
    assert info["overall"]["n_episodes"] == 1
    assert info["protocol"]["checkpoint_sha256"] == checkpoint_hash(snapshot)
