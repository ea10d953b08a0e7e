"""The recipe configuration (tyro): per-field help, configuration files, a run's saved recipe,
--resume against a changed recipe, errors on bad input, the experiments' override strings; and
the memory plan (fourdvla.train.plan)."""

import dataclasses
import json
from dataclasses import fields

import pytest
import torch
import yaml
from helpers import make_episode

from fourdvla.cli import main
from fourdvla.cli.train import parse_command
from fourdvla.data.store import EpisodeStore
from fourdvla.experiments.common import Recording, Training
from fourdvla.experiments.history import ARMS, BUDGET_ARMS, HistoryProtocol
from fourdvla.sim.cameras import view_name
from fourdvla.train import get_recipe
from fourdvla.train.plan import (
    GPU_COUNTS,
    INSTRUCTION,
    Measured,
    Stack,
    layer_bytes,
    measure,
    memory_plan,
    per_gpu,
)
from fourdvla.train.recipes import ModelFields, Recipe, load_recipe, recipe_changes

# A run of two optimizer steps on four tiny episodes: seconds.
RUN = [
    "--recipe",
    "demo-cpu",
    "--batch-size",
    "4",
    "--num-workers",
    "0",
    "--max-steps",
    "2",
    "--checkpoint-every",
    "1",
    "--model.views",
    "agentview",
    "--model.current-size",
    "56,56",
    "--model.num-frames",
    "2",
    "--model.head-hidden",
    "64",
]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    store = EpisodeStore(tmp_path_factory.mktemp("config") / "store", create=True)
    for i in range(4):
        store.write(f"ep{i}", make_episode(steps=10, seed=i, views=("agentview",)))
    return store


@pytest.fixture(scope="module")
def run(store, tmp_path_factory):
    out = tmp_path_factory.mktemp("config") / "run"
    assert main(["train", *RUN, "--data", str(store.root), "--out", str(out)]) == 0
    return out


def test_help_shows_every_recipe_and_model_field_with_the_recipes_values(capsys):
    with pytest.raises(SystemExit) as exit:
        main(["train", "--recipe", "libero-finetune", "--help"])
    assert exit.value.code == 0
    shown = " ".join(capsys.readouterr().out.split())  # unwrapped
    for f in fields(Recipe):
        if f.name not in ("name", "model"):
            assert f"--{f.name.replace('_', '-')} " in shown, f.name
    for name in ModelFields.__annotations__:
        assert f"--model.{name.replace('_', '-')} " in shown, name
    assert "--model.internvl" not in shown and "--name " not in shown
    # The chosen recipe's values are the defaults shown, each field with its docstring.
    assert "Global batch (all processes and accumulation steps together). (default: 128)" in shown
    assert "--model.current-size INT INT" in shown and "(default: 448 448)" in shown
    assert "temporal window n: the frames t" in shown  # FourDVLAConfig's own docstring
    assert "--resume " in shown and "--allow-changed-config " in shown and "--plan " in shown


def test_a_yaml_config_is_the_named_recipe_with_its_fields(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text(
        "name: libero-finetune\nmax_steps: 5\naugment: false\nlearning_rate: 1.0e-4\n"
        "view_pool: [mv_000, mv_015]\nmodel:\n  window: 8\n  views: [agentview, wrist]\n"
    )
    base = get_recipe("libero-finetune")
    expected = dataclasses.replace(
        base,
        max_steps=5,
        augment=False,
        learning_rate=1e-4,
        view_pool=("mv_000", "mv_015"),
        model={**base.model, "window": 8, "views": ("agentview", "wrist")},
    )
    loaded = load_recipe(path)
    assert loaded == expected
    # The command line overrides the file, and the file written back loads to the same recipe.
    command = parse_command(["--config", str(path), "--model.window", "4", "--seed", "3"])
    assert command.settings == dataclasses.replace(
        expected, seed=3, model={**expected.model, "window": 4}
    )
    again = tmp_path / "again.yaml"
    again.write_text(yaml.safe_dump(json.loads(json.dumps(loaded.to_dict()))))
    assert load_recipe(again) == loaded


def test_a_runs_saved_configuration_repeats_its_recipe(run, store, tmp_path):
    saved = run / "recipe.json"
    ran = parse_command(RUN).settings
    assert load_recipe(saved) == ran
    # Repeated from recipe.json alone: the same recipe, written the same way.
    again = tmp_path / "again"
    argv = ["--config", str(saved), "--data", str(store.root), "--out", str(again)]
    assert main(["train", *argv, "--wandb-project", "repeats"]) == 0
    assert (again / "recipe.json").read_text() == saved.read_text()
    # The tracker project names TensorBoard's folder (and wandb's project).
    assert any((again / "tensorboard" / "repeats").glob("events.out.tfevents.*"))
    assert any((run / "tensorboard" / "fourdvla").glob("events.out.tfevents.*"))


def test_resume_refuses_a_changed_field_unless_asked(run, store, capsys):
    data = ["--data", str(store.root), "--out", str(run), "--resume"]
    assert main(["train", *RUN, *data, "--max-steps", "3", "--model.sampler", "uniform"]) == 2
    err = capsys.readouterr().err
    assert "max_steps 2 (now 3)" in err and "model.sampler unset (now 'uniform')" in err
    assert "--allow-changed-config" in err
    assert json.loads((run / "recipe.json").read_text())["max_steps"] == 2  # untouched
    code = main(["train", *RUN, *data, "--max-steps", "3", "--allow-changed-config"])
    assert code == 0
    assert "trained 3 steps" in capsys.readouterr().out
    assert json.loads((run / "recipe.json").read_text())["max_steps"] == 3


def test_recipe_changes_name_each_field():
    base = get_recipe("demo-cpu")
    stored = json.loads(json.dumps(base.to_dict()))
    changed = dataclasses.replace(
        base, batch_size=8, model={**base.model, "window": 4, "sampler": "uniform"}
    )
    del stored["model"]["chunk"]
    assert recipe_changes(stored, changed) == [
        "model.window 10 (now 4)",
        "model.chunk unset (now 8)",
        "model.sampler unset (now 'uniform')",
        "batch_size 32 (now 8)",
    ]
    assert recipe_changes(json.loads(json.dumps(base.to_dict())), base) == []
    # A run started before a field existed: absent at its default is the same run, not else.
    older = json.loads(json.dumps(base.to_dict()))
    del older["gradient_checkpointing"]
    assert recipe_changes(older, base) == []
    assert recipe_changes(older, dataclasses.replace(base, gradient_checkpointing=True)) == [
        "gradient_checkpointing unset (now True)"
    ]


def test_bad_values_are_clear_errors(tmp_path, capsys):
    recipe = get_recipe("demo-cpu")
    for assignment, message in (
        ("max_step=3", "Unrecognized options: --max_step=3"),
        ("model.spacial=true", "Perhaps you meant: --model.spatial"),
        ("model.internvl={}", "Unrecognized options: --model.internvl"),
        ("max_steps=1.5", "Error parsing --max-steps: invalid literal for int()"),
        ("augment=maybe", "'maybe' is not a boolean"),
        ("precision=fp16", "invalid choice 'fp16' for argument '--precision'"),
        ("model.current_size=56,56,56", "Error parsing --model.current-size"),
        ("checkpoint_every=0", "checkpoint_every: must be >= 1"),
        ("max_steps", "is not key=value"),
    ):
        with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
            recipe.override([assignment])
    for text, message in (
        ("name: demo-cpu\nbogus: 1\n", "Unrecognized options: --bogus=1"),
        ("name: demo-cpu\nmodel:\n  window: many\n", "Error parsing --model.window"),
        ("name: demo-cpu\ninit_from: null\n", "init_from: no value"),
        ("max_steps: 3\n", "names no recipe"),
        ("- 1\n", "is not a mapping"),
        # PyYAML's several lines (the text, a caret) as one: where and what.
        (
            "name: demo-cpu\n  max_steps: 3\n",
            r"not valid YAML: mapping values are not "
            r"allowed here \(line 2, column 12\)$",
        ),
        (
            "name: [demo-cpu\n",
            r"not valid YAML: expected ',' or ']', but got '<stream end>' "
            r"\(line 2, column 1\)$",
        ),
    ):
        (tmp_path / "bad.yaml").write_text(text)
        with pytest.raises(ValueError, match=message) as error:
            load_recipe(tmp_path / "bad.yaml")
        assert "\n" not in str(error.value)
    with pytest.raises(ValueError, match=r"config: cannot read .*absent\.yaml \(No such file"):
        load_recipe(tmp_path / "absent.yaml")
    (tmp_path / "other.yaml").write_text("name: droid-pretrain\n")
    with pytest.raises(ValueError, match="derives from recipe 'droid-pretrain', not 'demo-cpu'"):
        load_recipe(tmp_path / "other.yaml", "demo-cpu")
    # On the command line: tyro's message and exit status 2; fourdvla's for the rest.
    with pytest.raises(SystemExit) as exit:
        main(["train", "--recipe", "demo-cpu", "--max-step", "3", "--plan"])
    assert exit.value.code == 2 and "--max-step" in capsys.readouterr().err
    assert main(["train", "--recipe", "demo"]) == 2
    assert "recipe: unknown 'demo'" in capsys.readouterr().err
    assert main(["train", "--max-steps", "3"]) == 2
    assert "recipe: name one with --recipe" in capsys.readouterr().err
    assert main(["train", "--recipe", "demo-cpu"]) == 2
    assert "training needs --data STORE and --out FOLDER" in capsys.readouterr().err
    assert (
        main(["train", "--recipe", "demo-cpu", "--data", "d", "--out", "o", "--wandb-entity", "me"])
        == 2
    )
    assert "add --wandb" in capsys.readouterr().err


# The history experiment's arms: what each override string sets, written out by hand.
ARM_FIELDS = {
    "model.num_frames=1": {"num_frames": 1},
    "model.sampler=uniform": {"sampler": "uniform"},
    "model.sampler=grid": {"sampler": "grid"},
    "model.sampler=qformer": {"sampler": "qformer"},
    "model.sampler=adaptive": {"sampler": "adaptive"},
    "model.window=5": {"window": 5},
    "model.window=20": {"window": 20},
    "model.num_frames=2": {"num_frames": 2},
    "model.num_frames=5": {"num_frames": 5},
    "model.temporal=additive": {"temporal": "additive"},
    "model.temporal=sinusoidal": {"temporal": "sinusoidal"},
    "model.temporal=absolute": {"temporal": "absolute"},
    "model.temporal=none": {"temporal": "none"},
    "model.head=autoregressive": {"head": "autoregressive"},
    "model.head=diffusion": {"head": "diffusion"},
    "model.proprio=true": {"proprio": True},
    "model.history_from_current=true": {"history_from_current": True},
    "model.history_pool=2": {"history_pool": 2},
}


def test_the_experiments_override_strings_give_the_same_recipes():
    base = get_recipe("demo-cpu")
    protocol = HistoryProtocol()
    t = protocol.training
    for arm in ARMS + BUDGET_ARMS:
        model = {**base.model, "views": protocol.recording.cameras}
        for assignment in arm.overrides:
            model.update(ARM_FIELDS[assignment])
        expected = dataclasses.replace(
            base,
            model=model,
            seed=2,
            max_steps=t.steps,
            batch_size=t.batch_size,
            checkpoint_every=t.checkpoint_every,
        )
        assert protocol.recipe(arm, 2) == expected, arm.name
    training, recording = Training(), Recording()
    for arm, spatial in (("rgb", False), ("3d", True)):
        expected = dataclasses.replace(
            base,
            model={**base.model, "views": ("rig",), "spatial": spatial},
            view_pool=tuple(f"mv_{round(a) % 360:03d}" for a in recording.pool),
            chaos_rotation_deg=90.0,
            chaos_translation_m=0.5,
            seed=1,
            max_steps=training.steps,
            batch_size=training.batch_size,
            checkpoint_every=training.checkpoint_every,
        )
        assert training.recipe(recording, arm, 1, 90, 0.5) == expected
        assert expected.view_pool[1] == view_name(recording.pool[1])


# ------------------------------------------------------------------------------- memory plan


def test_the_plan_counts_the_built_models_parameters():
    recipe = get_recipe("demo-cpu").override(["model.views=agentview", "model.freeze_vision=true"])
    measured = measure(recipe)
    from fourdvla.train.trainer import build_model

    model = build_model(recipe)  # real weights: the independent count
    params = list(model.parameters())
    assert measured.parameters == sum(p.numel() for p in params)
    assert measured.trainable == sum(p.numel() for p in params if p.requires_grad)
    frozen = sum(p.numel() for p in model.vlm.vision_tower.parameters())
    assert measured.parameters - measured.trainable == frozen > 0
    layer = model.vlm.language_model.layers[0]
    assert measured.largest_layer >= sum(p.numel() for p in layer.parameters())
    assert measured.decoder.layers == len(model.vlm.language_model.layers)
    assert not measured.vision.trains and measured.decoder.trains
    # The language model's tokens: the prompt the processor builds, plus the action query.
    prompt = model.processor.prompt_ids(INSTRUCTION, model.config.num_frames - 1)
    assert measured.lm_tokens == len(prompt) + 1
    # The vision tower's: each current view's and history frame's patches and class token.
    current, history = (112 // 14) ** 2 + 1, (56 // 14) ** 2 + 1
    assert measured.vision_tokens == current + (model.config.num_frames - 1) * history
    # history_from_current: training encodes the history frames at the current size.
    derived = measure(recipe.override(["model.history_from_current=true"]))
    assert derived.vision_tokens == current * model.config.num_frames


def _measured(trainable: int) -> Measured:
    """Counts made up for the formulas: 1000 parameters, two stacks of 2 layers (h 64)."""
    stack = Stack("decoder", 2, 64, 128, 4, 32, True)
    vision = dataclasses.replace(stack, kind="vision")
    return Measured(1000, trainable, 100, 200, 150, stack, vision, 10, 3, 20)


def test_fsdp_divides_the_states_by_the_gpus_and_ddp_does_not():
    recipe = get_recipe("libero-finetune")
    m = _measured(trainable=800)
    one_ddp = per_gpu(m, recipe, 1, "DDP", False)
    assert (one_ddp.weights, one_ddp.gradients, one_ddp.optimizer) == (4000, 3200, 6400)
    for n in GPU_COUNTS:
        fsdp, ddp = per_gpu(m, recipe, n, "FSDP", False), per_gpu(m, recipe, n, "DDP", False)
        assert (fsdp.weights, fsdp.gradients, fsdp.optimizer) == (4000 / n, 3200 / n, 6400 / n)
        assert ddp.weights == 4000 and ddp.optimizer == 6400
        assert ddp.gradients == (3200 if n == 1 else 6400)  # DDP's buckets from 2 GPUs on
        assert fsdp.micro_batch == ddp.micro_batch == 128 // n
        assert fsdp.activations == ddp.activations == (128 // n) * fsdp.activations_per_sample
    # A micro-batch that does not split over the GPUs is marked and never fits.
    odd = per_gpu(m, dataclasses.replace(recipe, batch_size=6), 4, "FSDP", False)
    assert odd.micro_batch == 0 and not odd.fits


def test_frozen_parameters_get_no_gradient_or_optimizer_memory():
    recipe = get_recipe("libero-finetune")
    all_trained, half_frozen = _measured(trainable=1000), _measured(trainable=500)
    for strategy in ("DDP", "FSDP"):
        a = per_gpu(all_trained, recipe, 8, strategy, False)
        b = per_gpu(half_frozen, recipe, 8, strategy, False)
        assert a.weights == b.weights  # frozen weights are still held
        assert b.gradients == a.gradients / 2 and b.optimizer == a.optimizer / 2


def test_checkpointing_keeps_layer_inputs_and_one_layer():
    recipe = get_recipe("libero-finetune")
    m = _measured(trainable=800)
    full, ckpt = per_gpu(m, recipe, 8, "FSDP", False), per_gpu(m, recipe, 8, "FSDP", True)
    decoder, vision = layer_bytes(m.decoder, 2), layer_bytes(m.vision, 2)
    # The decoder over its 10 tokens, the vision stack (it trains here) over its 20; 2 layers.
    assert full.activations_per_sample == 10 * 2 * decoder + 20 * 2 * vision
    inputs = 2 * 4 * 64  # each layer's fp32 input
    assert ckpt.activations_per_sample == 10 * (inputs + decoder) + 20 * (inputs + vision)


def _saved_bytes_per_token(layer, hidden: int, autocast: bool, **kwargs) -> float:
    """Bytes autograd keeps for the backward pass of ``layer`` per token: the slope between two
    sequence lengths of the saved tensors (weights, and their casts, excluded)."""
    sizes = []
    for length in (32, 64):
        x = torch.randn(1, length, hidden, requires_grad=True)
        saved: dict[int, int] = {}

        def pack(t, saved=saved):
            saved[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
            return t

        extra = {k: v(x) if callable(v) else v for k, v in kwargs.items()}
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
                layer(x, **extra)
        sizes.append(sum(saved.values()))
    return (sizes[1] - sizes[0]) / 32


@pytest.mark.parametrize("autocast", [True, False])
def test_the_activation_formulas_match_what_autograd_saves(autocast):
    from transformers import InternVLVisionConfig, Qwen2Config
    from transformers.models.internvl.modeling_internvl import InternVLVisionLayer
    from transformers.models.qwen2.modeling_qwen2 import Qwen2DecoderLayer, Qwen2RotaryEmbedding

    w = 2 if autocast else 4
    h, i, heads, kv_heads = 128, 352, 8, 2
    text = Qwen2Config(
        hidden_size=h,
        intermediate_size=i,
        num_attention_heads=heads,
        num_key_value_heads=kv_heads,
        attn_implementation="sdpa",
    )
    rope = Qwen2RotaryEmbedding(text)

    def position_embeddings(x):
        return rope(x, torch.arange(x.shape[1])[None])

    measured = _saved_bytes_per_token(
        Qwen2DecoderLayer(text, 0),
        h,
        autocast,
        position_embeddings=position_embeddings,
        attention_mask=None,
    )
    rotary = 2 * 4 * (h // heads)  # cos and sin (float32), computed once for every layer
    decoder = Stack("decoder", 1, h, i, heads, kv_heads * h // heads, True)
    assert measured - rotary == layer_bytes(decoder, w)
    vision = InternVLVisionConfig(
        hidden_size=h, intermediate_size=i, num_attention_heads=heads, attn_implementation="sdpa"
    )
    measured = _saved_bytes_per_token(InternVLVisionLayer(vision), h, autocast)
    assert measured == layer_bytes(Stack("vision", 1, h, i, heads, h, True), w)


def test_plan_command_prints_the_table(capsys):
    assert main(["train", "--recipe", "demo-cpu", "--plan", "--batch-size", "64"]) == 0
    out = capsys.readouterr().out
    assert "measured (model on the meta device)" in out and "computed" in out
    rows = [line for line in out.splitlines() if line.split()[:1] and line.split()[0].isdigit()]
    assert len(rows) == len(GPU_COUNTS) * 4  # DDP and FSDP, with and without checkpointing
    assert memory_plan(get_recipe("demo-cpu"))[0].parameters == int(
        out.split("parameters ")[1].split(":")[0].replace(",", "")
    )


def test_every_model_field_has_help_of_its_own():
    from fourdvla.model.configuration import FourDVLAConfig
    from fourdvla.train.recipes import BACKBONE_FIELDS, _config_docs

    docs = _config_docs()
    shown = [f.name for f in dataclasses.fields(FourDVLAConfig) if f.name not in BACKBONE_FIELDS]
    assert all(docs[name] for name in shown)
    pairs = [("current_size", "history_size"), ("window", "num_frames"), ("chunk", "head_hidden")]
    pairs += [("lambda_d", "direction_eps"), ("diffusion_steps", "diffusion_inference_steps")]
    assert all(docs[a] != docs[b] for a, b in pairs)
