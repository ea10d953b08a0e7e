"""A FourDVLA's from_pretrained folder: writing it with its model card, reading it from a folder
or a Hub repository, starting from an InternVL checkpoint, and pushing it to the Hub.

The folder holds config.json (the FourDVLAConfig, the backbone's InternVLConfig included),
model.safetensors (every weight; never pickle), the tokenizer files, action_stats.json (when the
model has statistics) and README.md (``fourdvla.model.card``). These are the bodies of
``FourDVLA``'s methods of the same names; ``cls`` is the FourDVLA class.
"""

from __future__ import annotations

import json
import logging
import stat
import tempfile
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from transformers import AutoModel, InternVLConfig

from fourdvla.hardware import runtime_dtype
from fourdvla.model.card import CARD_FILE, model_card
from fourdvla.model.configuration import FourDVLAConfig
from fourdvla.model.hub import resolve_checkpoint, upload_checkpoint
from fourdvla.model.processor import FourDVLAProcessor
from fourdvla.normalize import ActionNormalizer

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"

log = logging.getLogger(__name__)


def from_internvl(
    cls,
    path: str | Path,
    dtype: torch.dtype | None,
    normalizer: ActionNormalizer | None,
    *,
    revision: str | None = None,
    cache_dir: str | Path | None = None,
    token: str | bool | None = None,
    **overrides,
):
    """A FourDVLA on a transformers-format InternVL checkpoint, a folder or a Hub repository id,
    with the checkpoint's tokenizer; the 4D parts freshly initialised."""
    from transformers import AutoTokenizer, InternVLForConditionalGeneration

    folder = resolve_checkpoint(path, revision=revision, cache_dir=cache_dir, token=token)
    if not (folder / CONFIG_FILE).exists():
        raise ValueError(f"path: {path} has no {CONFIG_FILE}; expected an InternVL checkpoint")
    if dtype is None:  # InternVL's weights are bf16: kept, except on a CPU without bf16 units
        dtype = runtime_dtype(torch.bfloat16, "cuda" if torch.cuda.is_available() else "cpu")
    full = InternVLForConditionalGeneration.from_pretrained(folder, dtype=dtype)
    vlm = full.model
    del full
    # The repository id names the backbone on the Hub (the card's base_model); a local folder
    # is named by its absolute path, which no repository id can be mistaken for.
    from_hub = folder != Path(path).expanduser()
    backbone = str(path) if from_hub else str(folder.resolve())
    config = FourDVLAConfig(internvl=vlm.config.to_dict(), backbone=backbone, **overrides)
    tokenizer = AutoTokenizer.from_pretrained(folder)
    return cls(config, vlm, FourDVLAProcessor(config, tokenizer, normalizer))


def save_pretrained(model, directory: str | Path, **card_facts) -> None:
    """Write the folder; ``card_facts`` go to ``card.model_card``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    config = model.config.to_dict()
    config["internvl"] = model.vlm.config.to_dict()
    (directory / CONFIG_FILE).write_text(json.dumps(config, indent=2))
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    save_file(state, directory / WEIGHTS_FILE, metadata={"format": "pt"})
    # safetensors writes through a private temporary file, so the weights would be readable by
    # their owner alone: they get the mode config.json was created with (the umask's), so whoever
    # may read the folder may load it.
    (directory / WEIGHTS_FILE).chmod(stat.S_IMODE((directory / CONFIG_FILE).stat().st_mode))
    model.processor.save_pretrained(directory)
    card = model_card(
        FourDVLAConfig.from_dict(config),
        model.processor.normalizer,
        parameter_counts(model),
        **card_facts,
    )
    card.save(directory / CARD_FILE)


def parameter_counts(model) -> dict[str, int]:
    """Parameters of the whole model and of its parts, for the model card."""
    parts = {
        "total": model,
        "vision tower": model.vlm.vision_tower,
        "language model": model.vlm.language_model,
    }
    counts = {name: sum(p.numel() for p in part.parameters()) for name, part in parts.items()}
    counts["4D parts, projector and head"] = (
        counts["total"] - counts["vision tower"] - counts["language model"]
    )
    return counts


def push_to_hub(
    model,
    repo_id: str,
    *,
    commit_message: str = "Upload FourDVLA checkpoint",
    private: bool | None = None,
    token: str | bool | None = None,
    branch: str | None = None,
    create_pr: bool = False,
    endpoint: str | None = None,
    **card_facts,
):
    """Save the folder, its card naming ``repo_id``, to a temporary folder and upload that."""
    with tempfile.TemporaryDirectory() as folder:
        save_pretrained(model, folder, repo_id=repo_id, **card_facts)
        return upload_checkpoint(
            folder,
            repo_id,
            commit_message=commit_message,
            private=private,
            token=token,
            branch=branch,
            create_pr=create_pr,
            endpoint=endpoint,
        )


def from_pretrained(
    cls,
    directory: str | Path,
    dtype: torch.dtype | None,
    device,
    *,
    revision: str | None = None,
    cache_dir: str | Path | None = None,
    token: str | bool | None = None,
    **overrides,
):
    """Read a folder or a Hub repository of one, ``overrides`` applied
    (``FourDVLA.from_pretrained``)."""
    from transformers.initialization import no_init_weights

    directory = resolve_checkpoint(directory, revision=revision, cache_dir=cache_dir, token=token)
    missing = [f for f in (CONFIG_FILE, WEIGHTS_FILE) if not (directory / f).exists()]
    if missing:
        raise ValueError(f"checkpoint: {directory} is missing {', '.join(missing)}")
    if "internvl" in overrides:
        raise ValueError("overrides: the backbone (internvl) comes from the checkpoint")
    config = FourDVLAConfig.load(directory / CONFIG_FILE).replace(**overrides)
    state = load_file(directory / WEIGHTS_FILE)
    # Unasked, the weights run as stored, but not in half precision on a CPU without bf16 units.
    dtype = dtype or runtime_dtype(state["action_query"].dtype, device)
    processor = FourDVLAProcessor.from_pretrained(directory, config)
    with no_init_weights():  # every backbone weight is overwritten below
        vlm = AutoModel.from_config(InternVLConfig(**config.internvl), dtype=dtype)
    # Outside no_init_weights: a 4D part the checkpoint cannot fill keeps a proper init.
    model = cls(config, vlm, processor)
    own = model.state_dict()
    reinit = sorted(k for k in own if k not in state or state[k].shape != own[k].shape)
    dropped = sorted(k for k in state if k not in own)
    changed = [k for k in (*reinit, *dropped) if k.startswith("vlm.")]
    if changed or ((reinit or dropped) and not overrides):
        raise ValueError(
            f"checkpoint: weights do not match the config (missing or resized {reinit[:5]},"
            f" unexpected {dropped[:5]})"
        )
    if reinit or dropped:
        log.warning(
            "from_pretrained %s: re-initialised %s and dropped %s for the new config",
            directory,
            reinit or "nothing",
            dropped or "nothing",
        )
    # Copies (and casts) into the parameters; buffers that transformers keeps in float32,
    # such as the rotary frequencies, stay as they were built.
    model.load_state_dict({k: v for k, v in state.items() if k not in reinit}, strict=False)
    return model.to(device=device)
