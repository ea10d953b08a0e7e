"""The model card (README.md) of a fourdvla checkpoint, in the Hub's format.

The YAML front matter carries what the Hub indexes (library_name, pipeline_tag robotics, tags,
license when given, base_model when the backbone came from a Hub repository); the body states
what a user must get right to run the model: the architecture, the action convention, the
frames, the calibrated inputs per camera, the history settings and the action statistics. All
of it is read from the checkpoint's config and statistics, with the conventions of
docs/conventions.md, except what a checkpoint does not record and the caller may give: the
license and the training data's action units and rotation parametrisation.
"""

from __future__ import annotations

import json
from pathlib import Path

from huggingface_hub import ModelCard, ModelCardData

from fourdvla.geometry import ROTATION_FORMATS
from fourdvla.model.configuration import BACKBONES, FourDVLAConfig
from fourdvla.model.heads import HEADS
from fourdvla.model.hub import is_repo_id
from fourdvla.normalize import GRIPPER, ActionNormalizer

CARD_FILE = "README.md"
ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")
STATISTICS = ("q01", "q99", "mean", "std", "min", "max")

_ROTATIONS = {
    "rotvec": "an axis-angle (rotation) vector, as LIBERO's OSC controller reads it",
    "euler_xyz": (
        "extrinsic xyz Euler angles: roll about base x, then pitch about base y, then yaw about "
        "base z, R = Rz(yaw) Ry(pitch) Rx(roll), as the DROID conversion writes them"
    ),
}
_SAMPLERS = {
    "mbs": "memory bank sampling (the paper's Algorithm 1) over 16 x 16 thumbnail features",
    "uniform": "k evenly spaced frames of the window",
    "single": "none: the current frame alone",
    "grid": "uniform k, each history frame pooled to a grid plus learned context tokens",
    "qformer": "uniform k, each history frame read by a per-frame Q-Former",
    "adaptive": "adaptive pooling over every frame of the window (at most k - 1 kept)",
}
_TEMPORAL = {
    "concat": "a learnable token per frame, before its vision tokens, over offsets 0 .. n - 1",
    "additive": "a learnable code per offset 0 .. n - 1, added to the frame's tokens",
    "sinusoidal": "fixed sin/cos codes of the offset, added to the frame's tokens",
    "absolute": "a learnable code per episode step, added to the frame's tokens",
    "none": "none",
}


def model_card(
    config: FourDVLAConfig,
    normalizer: ActionNormalizer | None,
    parameters: dict[str, int],
    *,
    repo_id: str | None = None,
    license: str | None = None,
    action_units: str | None = None,
    action_rotation: str | None = None,
) -> ModelCard:
    """The card of a model with this ``config`` (its ``internvl`` the backbone's actual config)
    and ``normalizer``; ``parameters`` maps part names to parameter counts (the first the
    total). ``repo_id`` names the checkpoint in the usage lines; ``license`` (a Hub licence
    id), ``action_units`` and ``action_rotation`` (one of ``ROTATION_FORMATS``) are stated when
    given and said to be unrecorded otherwise."""
    if action_rotation is not None and action_rotation not in ROTATION_FORMATS:
        raise ValueError(f"action_rotation: {action_rotation!r} is not one of {ROTATION_FORMATS}")
    hub_backbone = "/" in config.backbone and is_repo_id(config.backbone)
    data = ModelCardData(
        library_name="fourdvla",
        pipeline_tag="robotics",
        license=license,
        base_model=config.backbone if hub_backbone else None,
        tags=["robotics", "vision-language-action", "4d-vla", "internvl", "rgb-d"],
    )
    sections = [
        _title(config),
        _usage(repo_id or "path/to/this/checkpoint"),
        _architecture(config, parameters),
        _actions(config, action_units, action_rotation),
        _frames_and_inputs(config),
        _history(config),
        _normalisation(normalizer),
        _configuration(config),
        _files(normalizer),
    ]
    return ModelCard(f"---\n{data.to_yaml()}\n---\n\n" + "\n\n".join(sections) + "\n")


def _backbone_name(backbone: str) -> str:
    # A local folder's path says nothing to a reader elsewhere; its last part names the model.
    return backbone if backbone in BACKBONES or is_repo_id(backbone) else Path(backbone).name


def _title(config: FourDVLAConfig) -> str:
    return (
        f"# 4D-VLA policy on {_backbone_name(config.backbone)}\n\n"
        "A fourdvla checkpoint of 4D-VLA (*4D-VLA: "
        "Spatiotemporal Vision-Language-Action Pretraining with Cross-Scene Calibration*, "
        "NeurIPS 2025): from calibrated RGB-D views, a short history and a language "
        "instruction, end-effector actions in the robot base frame."
    )


def _usage(name: str) -> str:
    return (
        "## Use\n\n```python\nfrom fourdvla.policy import FourDVLAPolicy\n\n"
        f'policy = FourDVLAPolicy.from_pretrained("{name}")\n'
        "action = policy.act(observation)  # see the inputs below\n```\n\n"
        f"or serve it to robots: `fourdvla serve {name}`."
    )


def _architecture(config: FourDVLAConfig, parameters: dict[str, int]) -> str:
    vision, text = config.internvl["vision_config"], config.internvl["text_config"]
    counts = ", ".join(f"{part} {n / 1e6:.2f} M" for part, n in parameters.items())
    spatial = (
        f"MLP(3 + 6 x {config.fourier_bands} Fourier features -> {config.spatial_hidden} -> "
        f"{vision['hidden_size']}) of each patch's 3D point, added to the vision features"
        if config.spatial
        else "off (RGB only)"
    )
    rows = [
        (
            "backbone",
            f"`{_backbone_name(config.backbone)}` (InternVL; language-model head dropped)",
        ),
        (
            "vision tower (InternViT)",
            f"{vision['num_hidden_layers']} layers, width {vision['hidden_size']}, "
            f"{vision['num_attention_heads']} heads, {config.patch_size} px patches, "
            f"{'frozen' if config.freeze_vision else 'trained'}",
        ),
        (
            "projector",
            f"pixel shuffle {config.shuffle} x {config.shuffle}, MLP to the language model",
        ),
        (
            "language model",
            f"`{text['model_type']}`, {text['num_hidden_layers']} layers, width "
            f"{text['hidden_size']}, {text['num_attention_heads']} heads "
            f"({text['num_key_value_heads']} key-value), vocabulary {text['vocab_size']}",
        ),
        ("parameters", counts),
        ("spatial embedding E_S", spatial),
        ("temporal code E_T", _TEMPORAL[config.temporal]),
        ("action head", f"`{config.head}`: " + HEADS[config.head].describe(config)),
        (
            "proprioception",
            f"one token of the {config.proprio_dim}-value state" if config.proprio else "off",
        ),
    ]
    return "## Architecture\n\n" + _table(("part", "value"), rows)


def _actions(config: FourDVLAConfig, units: str | None, rotation: str | None) -> str:
    unrecorded = "not recorded in this checkpoint: the training data's"
    units_text = (
        units
        or f"{unrecorded} `action_units` (metres and radians for DROID-style data, LIBERO's "
        "OSC controller units for LIBERO)"
    )
    rotation_text = (
        f"`{rotation}`, {_ROTATIONS[rotation]}"
        if rotation
        else f"{unrecorded} `action_rotation`, "
        + " or ".join(f"`{k}` ({v})" for k, v in _ROTATIONS.items())
    )
    if config.chunk == 1:
        chunk = "one action a_t per step, and `FourDVLAPolicy.step` returns (7,)"
    else:
        chunk = (
            f"a chunk of **{config.chunk}** (a_t .. a_t+{config.chunk - 1}), and "
            f"`FourDVLAPolicy.step` returns ({config.chunk}, 7) (`act` executes it open loop)"
        )
    return (
        "## Actions\n\n"
        f"One action is `[dx, dy, dz, droll, dpitch, dyaw, gripper]`; the model predicts {chunk}."
        "\n\n"
        "- translation `dx, dy, dz`: a delta in the robot base frame; units: "
        f"{units_text}.\n"
        "- rotation `droll, dpitch, dyaw`: a delta applied in the base frame, "
        f"R_next = psi(dtheta) R_now; parametrisation: {rotation_text}.\n"
        "- gripper: 0 = open, 1 = closed. The head's score > 0 means closed (the MLP head's "
        "logit: sigmoid > 0.5); the policy returns 0.0 or 1.0.\n"
        "- the network predicts normalised actions; the policy un-normalises them with the "
        "statistics below."
    )


def _frames_and_inputs(config: FourDVLAConfig) -> str:
    h, w = config.current_size
    rows = [
        ("`instruction`", "str", "the language instruction"),
        ("`rgb`", "(H, W, 3) uint8", "RGB image, any size"),
        (
            "`depth`",
            "(H, W) float32",
            "metric z-depth in **metres** (not millimetres, not range along the ray); 0 or "
            "non-finite = missing",
        ),
        (
            "`K`",
            "(3, 3)",
            "intrinsics in pixels of that image, `[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`, "
            "pixel centres at +0.5",
        ),
        (
            "`cam_to_base`",
            "(4, 4)",
            "rigid camera-to-robot-base transform, p_base = R p_cam + T",
        ),
    ]
    if config.proprio:
        rows.append(("`state`", f"({config.proprio_dim},) float", "proprioception"))
    patch = config.patch_size
    depth_use = (
        f"Depth and calibration place each {patch} x {patch} patch's 3D point in the base frame "
        "(a patch "
        f"with under {config.min_valid_fraction:.0%} valid depth pixels gets no 3D embedding)."
        if config.spatial
        else "This model has no spatial embedding: depth and calibration are checked but do not "
        "change its actions."
    )
    views = ", ".join(f"`{v}`" for v in config.views)
    crop = "" if config.crop_area == 1 else f"centre-cropped to {config.crop_area:g} of its area, "
    return (
        "## Frames and inputs\n\n"
        "- **robot base frame**: the frame of the actions and of every 3D point (LIBERO's "
        "`robot0_base`, the Franka base for DROID). Units: metres and radians.\n"
        "- **camera frame**: OpenCV axes, x to the image right, y to the image bottom, z "
        "forward (out of the lens).\n"
        "- **`cam_to_base`**: takes camera-frame points to the base frame, p_base = R p_cam + T "
        "(orthonormal R, det +1, last row `0 0 0 1`).\n\n"
        f"An observation is a dict with `instruction` and `cameras` holding, for each of the "
        f"views {views} (the first is the primary view, the one kept as history):\n\n"
        + _table(("key", "type", "meaning"), rows)
        + f"\n\nEach view is {crop}resized to {h} x {w} (height x width), K following. "
        + depth_use
    )


def _history(config: FourDVLAConfig) -> str:
    needs = config.data_needs()
    rows = [("sampler", f"`{config.sampler}`: {_SAMPLERS[config.sampler]}")]
    if needs.num_frames > 1:
        height, width = config.history_size
        rows += [
            ("window n", f"{needs.window} frames (t, t - 1, ..., t - {needs.window - 1})"),
            ("k", f"{needs.num_frames} frames kept, the current one included"),
            ("history frames", f"the primary view at {height} x {width}, newest first"),
            ("tokens per history frame", str(config.tokens_per_history_frame())),
        ]
    rows.append(("temporal code", f"`{config.temporal}`: {_TEMPORAL[config.temporal]}"))
    return (
        "## History\n\n"
        + _table(("setting", "value"), rows)
        + "\n\n`FourDVLAPolicy` keeps the episode's frames itself: call `reset()` at each new "
        "episode and give it every step's observation."
    )


def _normalisation(normalizer: ActionNormalizer | None) -> str:
    head = "## Action statistics\n\n"
    if normalizer is None:
        return head + (
            "None: the translation and rotation outputs are in normalised units, and "
            "`FourDVLAPolicy` returns them so."
        )
    if normalizer.mode == "droid_scale":
        rows = [
            (f"`{n}`", f"{s:g}")
            for n, s in zip(ACTION_NAMES[:GRIPPER], normalizer.scale, strict=True)
        ]
        return head + (
            "`droid_scale` (the paper's pretraining): model target = action x scale for the "
            "first six dimensions; the gripper is not normalised.\n\n"
            + _table(("dimension", "scale"), rows)
        )
    stats = normalizer.stats
    rows = [
        (f"`{name}`", *(f"{getattr(stats, s)[i]:.6g}" for s in STATISTICS))
        for i, name in enumerate(ACTION_NAMES)
    ]
    return head + (
        "`bounds_q99` (OpenVLA's fine-tuning recipe): each of the first six dimensions is mapped "
        "from [q01, q99] to [-1, 1] and clipped; a dimension whose q99 - q01 is below "
        f"{normalizer.min_range:g} maps to 0 and back to its centre. The gripper (dimension "
        f"{GRIPPER}) is not normalised. Statistics of {stats.count} training actions, in the "
        "data's units:\n\n" + _table(("dimension", *STATISTICS), rows)
    )


def _configuration(config: FourDVLAConfig) -> str:
    rows = [
        (f"`{k}`", f"`{json.dumps(v)}`") for k, v in config.to_dict().items() if k != "internvl"
    ]
    return "## Configuration\n\n`FourDVLAConfig` (config.json):\n\n" + _table(
        ("field", "value"), rows
    )


def _files(normalizer: ActionNormalizer | None) -> str:
    stats = ", `action_stats.json` (the statistics)" if normalizer is not None else ""
    return (
        "## Files\n\n`config.json` (the configuration, the backbone's included), "
        f"`model.safetensors` (the weights), the tokenizer files{stats}."
    )


def _table(header: tuple[str, ...], rows: list[tuple[str, ...]]) -> str:
    lines = [" | ".join(header), " | ".join("---" for _ in header)]
    lines += [" | ".join(row) for row in rows]
    return "\n".join(f"| {line} |" for line in lines)
