"""Checkpoints (and datasets) by Hugging Face repository id: resolution through huggingface_hub's
cache, and upload.

A checkpoint name is a local folder when that folder exists (a local folder always wins); a
name that cannot be a repository id and is no folder is an error at once ("no such folder");
otherwise, given as a string of the Hub's repository id form (``org/name``), it is resolved by
``huggingface_hub.snapshot_download``, which keeps its cache (``cache_dir``, default
``HF_HUB_CACHE``), reads only the cache with ``HF_HUB_OFFLINE=1``, and takes a ``revision``
(branch, tag or commit hash) and a ``token`` for private repositories. A ``pathlib.Path`` is
always a local path, never a repository id.
"""

from __future__ import annotations

from pathlib import Path

from huggingface_hub import CommitInfo, HfApi, constants, snapshot_download
from huggingface_hub.errors import (
    HFValidationError,
    IncompleteSnapshotError,
    LocalEntryNotFoundError,
    RepositoryNotFoundError,
    RevisionNotFoundError,
)
from huggingface_hub.utils import validate_repo_id

# Weights in formats fourdvla never loads (pickle, other frameworks): a transformers-format
# repository may carry them beside its safetensors, and they would double the download.
NOT_LOADED = ("*.bin", "*.pt", "*.pth", "*.ckpt", "*.pkl", "*.h5", "*.msgpack", "*.onnx", "*.gguf")


def is_repo_id(name: str | Path) -> bool:
    """Whether ``name`` is a string of the Hub's repository id form (``org/name`` or ``name``)."""
    if isinstance(name, Path):
        return False
    try:
        validate_repo_id(name)
    except HFValidationError:
        return False
    return True


def resolve_checkpoint(
    name: str | Path,
    *,
    revision: str | None = None,
    cache_dir: str | Path | None = None,
    token: str | bool | None = None,
) -> Path:
    """The local folder of checkpoint ``name``: the folder itself if it exists (the caller reports
    what it lacks), else the cached snapshot of the Hub model repository ``name`` at
    ``revision`` (default "main"), downloaded unless offline (``resolve_snapshot``)."""
    return resolve_snapshot(
        name, revision=revision, cache_dir=cache_dir, token=token, ignore_patterns=NOT_LOADED
    )


def resolve_snapshot(
    name: str | Path,
    *,
    what: str = "checkpoint",
    repo_type: str = "model",
    revision: str | None = None,
    cache_dir: str | Path | None = None,
    token: str | bool | None = None,
    allow_patterns: list[str] | None = None,
    ignore_patterns: tuple[str, ...] | None = None,
) -> Path:
    """The local folder ``name``, or the cached snapshot of the Hub repository ``name`` (of
    ``repo_type``: "model" or "dataset") at ``revision`` with the files of ``allow_patterns``
    less ``ignore_patterns`` (fnmatch patterns), downloaded unless offline. ``what`` names it in
    errors.

    Raises FileNotFoundError saying there is no such folder: at once when ``name`` cannot be a
    repository id (a path such as ``./run/model`` or ``/data/ckpt``), and, naming the cache too,
    when the repository is not cached and the Hub cannot be used (``HF_HUB_OFFLINE=1`` or
    unreachable), or the Hub has no such repository or revision.
    """
    path = Path(name).expanduser()
    if path.is_dir():
        if revision is not None:
            raise ValueError(
                f"revision: {revision!r} is for a Hub repository, {name} is a local path"
            )
        return path
    if not is_repo_id(name):
        problem = "is not a folder" if path.exists() else "no such folder"
        raise FileNotFoundError(f"{what}: {path}: {problem}")
    cache = Path(cache_dir or constants.HF_HUB_CACHE).expanduser()
    try:
        folder = snapshot_download(
            name,
            repo_type=repo_type,
            revision=revision,
            cache_dir=cache,
            token=token,
            allow_patterns=allow_patterns,
            ignore_patterns=list(ignore_patterns) if ignore_patterns else None,
        )
    except IncompleteSnapshotError:
        raise  # its own message says which files the cached snapshot lacks
    except LocalEntryNotFoundError as exc:
        why = (
            "HF_HUB_OFFLINE is set"
            if constants.HF_HUB_OFFLINE
            else f"the Hub could not be reached: {exc.__cause__ or exc}"
        )
        kind = "" if repo_type == "model" else f" --repo-type {repo_type}"
        raise FileNotFoundError(
            f"{what}: no such folder {name!r}, and revision {revision or 'main'!r} of "
            f"the Hub repository {name!r} is not in the Hugging Face cache {cache} ({why}). "
            f"Download it once with network access (`hf download {name}{kind}`), point "
            "HF_HUB_CACHE at a cache that has it, or pass a local folder."
        ) from exc
    except (RepositoryNotFoundError, RevisionNotFoundError) as exc:
        raise FileNotFoundError(
            f"{what}: no such folder {name!r}, and the Hub refused it as a repository "
            f"(revision {revision or 'main'!r}): {exc}"
        ) from exc
    return Path(folder)


def upload_checkpoint(
    folder: str | Path,
    repo_id: str,
    *,
    commit_message: str,
    private: bool | None = None,
    token: str | bool | None = None,
    branch: str | None = None,
    create_pr: bool = False,
    endpoint: str | None = None,
) -> CommitInfo:
    """Upload a checkpoint folder as one commit of model repository ``repo_id`` (created if
    missing; ``branch`` created from main if missing). Returns huggingface_hub's CommitInfo
    (``oid``, ``commit_url``, ``pr_url``). ``endpoint`` defaults to ``HF_ENDPOINT``, the Hub."""
    api = HfApi(endpoint=endpoint, token=token)
    api.create_repo(repo_id, private=private, exist_ok=True)
    if branch is not None and not create_pr:
        api.create_branch(repo_id, branch=branch, exist_ok=True)
    return api.upload_folder(
        repo_id=repo_id,
        folder_path=folder,
        commit_message=commit_message,
        revision=branch,
        create_pr=create_pr,
    )
