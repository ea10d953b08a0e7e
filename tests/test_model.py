import json

import numpy as np
import pytest
import torch
from helpers import make_sample, randomise_spatial_embedding, small_model

from fourdvla.geometry import intrinsics_from_fov, look_at, patch_points, resize_intrinsics
from fourdvla.hardware import runtime_dtype
from fourdvla.model import BACKBONES, FourDVLA, FourDVLAConfig, Sample, action_loss
from fourdvla.model.processor import IMAGENET_MEAN
from fourdvla.normalize import ActionNormalizer, ActionStatistics
from fourdvla.synthetic import SyntheticScene


def predict(model, samples):
    with torch.no_grad():
        return model(model.processor.collate(samples)).prediction


def test_output_shapes_and_token_counts(episode):
    model = small_model(views=("agentview", "wrist"), chunk=3)
    samples = [make_sample(model, episode, 5, [1, 3]), make_sample(model, episode, 0, [])]
    assert predict(model, samples).shape == (2, 3, 7)

    cfg = FourDVLAConfig.from_preset("internvl2.5-1b", views=("front", "wrist"))
    assert cfg.tokens_per_image((448, 448)) == 256
    assert cfg.tokens_per_image((224, 224)) == 64
    assert cfg.tokens_per_image((252, 448)) == 144  # DROID's 448 x 252 frames

    tiny = FourDVLA.from_preset("tiny")  # the paper's 448 current / 224 history
    features = tiny.encode_images(torch.zeros(1, 3, 448, 448))
    assert features.shape == (1, 32 * 32, 64)
    tokens = tiny.spatial_tokens(
        features, torch.zeros(1, 32, 32, 3), torch.ones(1, 32, 32, dtype=torch.bool)
    )
    assert tokens.shape == (1, 256, 64)
    ids = tiny.processor.prompt_ids("open the drawer", num_history=5)
    assert int((ids == tiny.processor.image_token_id).sum()) == (256 + 1) + 5 * (64 + 1)


def test_rectangular_frames(episode):
    model = small_model(current_size=(84, 140), history_size=(56, 84))
    assert predict(model, [make_sample(model, episode, 4, [2])]).shape == (1, 1, 7)


def test_gradients_reach_the_new_parts_but_not_the_frozen_tower(episode):
    model = small_model()
    model.train()
    assert not model.vlm.vision_tower.training
    targets = torch.tensor([[[0.1, -0.2, 0.3, 0.0, 0.1, -0.1, 1.0]]])
    inputs = model.processor.collate([make_sample(model, episode, 6, [1, 2], actions=targets[0])])
    model(inputs).loss.backward()
    for name in (
        "spatial_embedding.mlp.2.weight",
        "temporal_encoding.embedding.weight",
        "action_head.0.weight",
        "action_query",
    ):
        grad = dict(model.named_parameters())[name].grad
        assert grad is not None and grad.abs().sum() > 0, name
    assert model.vlm.multi_modal_projector.linear_1.weight.grad.abs().sum() > 0
    assert all(p.grad is None and not p.requires_grad for p in model.vlm.vision_tower.parameters())


def test_depth_changes_the_action_but_not_in_masked_patches():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (112, 112, 3), dtype=np.uint8)
    K = intrinsics_from_fov(112, 112, np.deg2rad(60))
    pose = look_at([1.0, 0.0, 0.8], [0.4, 0.0, 0.0])

    def action(model, depth):
        camera = {"rgb": rgb, "depth": depth, "K": K, "cam_to_base": pose}
        view = model.processor.view(camera, model.config.current_size)
        sample = Sample(input_ids=model.processor.prompt_ids("stack the cube", 0), current=[view])
        return predict(model, [sample]), view.point_mask

    model = small_model(num_frames=1)
    randomise_spatial_embedding(model)
    base = np.full((112, 112), 1.2, dtype=np.float32)
    rows, cols = np.unravel_index(np.arange(180), (14, 14))
    base[rows, cols] = 0.0  # patch (0, 0): 16 of 196 pixels valid, fewer than 10%
    reference, mask = action(model, base)
    assert not mask[0, 0] and mask.sum() == 63

    masked_change = base.copy()
    masked_change[:14, :14][masked_change[:14, :14] > 0] = 2.5
    assert torch.equal(action(model, masked_change)[0], reference)
    valid_change = base.copy()
    valid_change[42:56, 42:56] = 0.6
    assert not torch.allclose(action(model, valid_change)[0], reference)

    flat = small_model(num_frames=1, spatial=False)  # control: without E_S depth is ignored
    assert torch.equal(action(flat, valid_change)[0], action(flat, base)[0])


@pytest.mark.parametrize("temporal", ["concat", "additive", "sinusoidal", "absolute"])
def test_permuting_history_offsets_changes_the_action(episode, temporal):
    model = small_model(temporal=temporal)
    sample = make_sample(model, episode, 8, [1, 4])
    swapped = make_sample(model, episode, 8, [1, 4])
    swapped.history_offsets = [4, 1]
    assert not torch.allclose(predict(model, [sample]), predict(model, [swapped]))


def test_without_temporal_encoding_offsets_are_ignored(episode):
    model = small_model(temporal="none")
    sample = make_sample(model, episode, 8, [1, 4])
    swapped = make_sample(model, episode, 8, [1, 4])
    swapped.history_offsets = [4, 1]
    assert torch.equal(predict(model, [sample]), predict(model, [swapped]))


def test_batching_and_left_padding_do_not_change_a_sample(episode):
    model = small_model()
    alone = predict(model, [make_sample(model, episode, 7, [2, 5])])
    together = predict(
        model, [make_sample(model, episode, 1, []), make_sample(model, episode, 7, [2, 5])]
    )
    torch.testing.assert_close(together[1:], alone, atol=1e-5, rtol=1e-5)


def test_a_tiny_batch_overfits(episode):
    torch.manual_seed(0)
    model = small_model()
    rng = np.random.default_rng(0)
    targets = rng.uniform(-1, 1, (4, 1, 7)).astype(np.float32)
    targets[..., 6] = [[1], [0], [1], [0]]
    samples = [
        make_sample(model, episode, t, [1, 2], actions=torch.from_numpy(a))
        for t, a in zip((3, 5, 7, 9), targets, strict=True)
    ]
    inputs = model.processor.collate(samples)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    model.train()
    losses = []
    for _ in range(150):
        out = model(inputs)
        optimizer.zero_grad()
        out.loss.backward()
        optimizer.step()
        losses.append(float(out.loss.detach()))
    assert set(out.losses) == {"loss", "translation", "rotation", "gripper", "direction"}
    assert losses[-1] < losses[0] / 10, (losses[0], losses[-1])


def test_loss_terms_against_an_independent_computation():
    rng = np.random.default_rng(1)
    pred = rng.normal(size=(3, 2, 7))
    target = rng.normal(size=(3, 2, 7))
    target[..., 6] = rng.integers(0, 2, (3, 2))
    target[0, 0, :3] = 0.0  # a still step: the direction of zero is zero
    eps = 1e-2

    def d(x):
        return x / (np.linalg.norm(x, axis=-1, keepdims=True) + eps)

    p = 1 / (1 + np.exp(-pred[..., 6]))
    expected = {
        "translation": np.linalg.norm(pred[..., :3] - target[..., :3], axis=-1).mean(),
        "rotation": np.linalg.norm(pred[..., 3:6] - target[..., 3:6], axis=-1).mean(),
        "gripper": -(target[..., 6] * np.log(p) + (1 - target[..., 6]) * np.log(1 - p)).mean(),
        "direction": np.linalg.norm(d(pred[..., :3]) - d(target[..., :3]), axis=-1).mean(),
    }
    got = action_loss(torch.from_numpy(pred), torch.from_numpy(target), lambda_d=0.5, eps=eps)
    for name, value in expected.items():
        assert float(got[name]) == pytest.approx(value, rel=1e-5), name
    total = sum(expected[k] for k in ("translation", "rotation", "gripper"))
    assert float(got["loss"]) == pytest.approx(total + 0.5 * expected["direction"], rel=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_save_and_load_give_identical_outputs(tmp_path, episode, dtype):
    stats = ActionStatistics.from_actions(np.random.default_rng(0).normal(size=(50, 7)))
    model = small_model(views=("agentview", "wrist"))
    model = FourDVLA.from_preset(
        "tiny",
        dtype=dtype,
        normalizer=ActionNormalizer("bounds_q99", stats),
        **{
            k: getattr(model.config, k)
            for k in ("views", "current_size", "history_size", "window", "num_frames")
        },
    )
    randomise_spatial_embedding(model)
    model.save_pretrained(tmp_path / "ckpt")
    files = {p.name for p in (tmp_path / "ckpt").iterdir()}
    assert {"config.json", "model.safetensors", "action_stats.json"} <= files
    assert not any(name.endswith((".bin", ".pt", ".pkl")) for name in files)

    # Unasked, the weights run as stored, except half precision on a CPU without bf16 units.
    assert FourDVLA.from_pretrained(tmp_path / "ckpt").dtype == runtime_dtype(dtype, "cpu")
    loaded = FourDVLA.from_pretrained(tmp_path / "ckpt", dtype=dtype)
    assert loaded.dtype == dtype
    assert loaded.processor.normalizer == model.processor.normalizer
    saved, original = loaded.config.to_dict(), model.config.to_dict()
    assert {k: v for k, v in saved.items() if k != "internvl"} == {
        k: v for k, v in original.items() if k != "internvl"
    }
    assert loaded.config.views == ("agentview", "wrist")
    for (name, a), (_, b) in zip(
        model.state_dict().items(), loaded.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), name
    samples = [make_sample(model, episode, 6, [1, 3]), make_sample(model, episode, 2, [1])]
    assert torch.equal(predict(model, samples), predict(loaded, samples))
    assert torch.equal(
        model.processor.prompt_ids("put the mug in the basket", 2),
        loaded.processor.prompt_ids("put the mug in the basket", 2),
    )


def test_from_pretrained_errors(tmp_path):
    with pytest.raises(ValueError, match="missing"):
        FourDVLA.from_pretrained(tmp_path)
    model = small_model()
    model.save_pretrained(tmp_path / "ckpt")
    config = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    config["spatial"] = False
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="do not match"):
        FourDVLA.from_pretrained(tmp_path / "ckpt")
    config["no_such_field"] = 1
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="unknown fields"):
        FourDVLA.from_pretrained(tmp_path / "ckpt")


def test_from_a_local_internvl_checkpoint(tmp_path, episode):
    from transformers import InternVLConfig, InternVLForConditionalGeneration

    from fourdvla.model.tokenizer import build_offline_tokenizer

    tokenizer = build_offline_tokenizer()
    internvl = json.loads(json.dumps(BACKBONES["tiny"]))
    internvl["text_config"]["vocab_size"] = len(tokenizer)
    internvl["image_token_id"] = tokenizer.convert_tokens_to_ids("<IMG_CONTEXT>")
    torch.manual_seed(3)
    reference = InternVLForConditionalGeneration(InternVLConfig(**internvl))
    reference.save_pretrained(tmp_path / "internvl")
    tokenizer.save_pretrained(tmp_path / "internvl")

    model = FourDVLA.from_internvl(
        tmp_path / "internvl", dtype=torch.float32, current_size=(112, 112), history_size=(56, 56)
    )
    for name, tensor in reference.model.vision_tower.state_dict().items():
        assert torch.equal(model.vlm.vision_tower.state_dict()[name], tensor), name
    for name, tensor in reference.model.language_model.state_dict().items():
        assert torch.equal(model.vlm.language_model.state_dict()[name], tensor), name
    assert predict(model, [make_sample(model, episode, 3, [1])]).shape == (1, 1, 7)
    with pytest.raises(FileNotFoundError, match="no such folder"):
        FourDVLA.from_internvl(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"no config\.json"):
        FourDVLA.from_internvl(tmp_path / "empty")


def _expected_parameters(internvl: dict) -> int:
    """Parameter count of the vision tower + projector + language model, from the published
    layer shapes (an independent count; no language-model head)."""
    v, t = internvl["vision_config"], internvl["text_config"]
    d, m, p = v["hidden_size"], v["intermediate_size"], v["patch_size"][0]
    positions = (v["image_size"][0] // p) ** 2 + 1
    vision = 3 * p * p * d + d + d + positions * d
    vision += v["num_hidden_layers"] * (4 * (d * d + d) + 2 * d * m + m + d + 4 * d + 2 * d)
    h, f = t["hidden_size"], t["intermediate_size"]
    kv = t["num_key_value_heads"] * h // t["num_attention_heads"]
    bias = t["model_type"] == "qwen2"  # Qwen2 has q/k/v biases, Llama none
    attention = 2 * h * h + 2 * h * kv + (h + 2 * kv if bias else 0)
    text = t["vocab_size"] * h + h + t["num_hidden_layers"] * (attention + 3 * h * f + 2 * h)
    projector = 8 * d + (4 * d * h + h) + (h * h + h)
    return vision + projector + text


@pytest.mark.parametrize("name", sorted(set(BACKBONES) - {"tiny", "small"}))  # test sizes
def test_published_architectures(name):
    from transformers import AutoModel, InternVLConfig

    with torch.device("meta"):
        vlm = AutoModel.from_config(InternVLConfig(**BACKBONES[name]))
    counted = sum(p.numel() for p in vlm.parameters())
    assert counted == _expected_parameters(BACKBONES[name])
    vision = sum(p.numel() for p in vlm.vision_tower.parameters())
    assert 300e6 < vision < 310e6  # InternViT-300M
    expected_total = {
        "internvl2.5-1b": 0.80e9,
        "internvl3-1b": 0.80e9,
        "internvl3-2b": 1.85e9,
        "internvl2.5-2b": 2.05e9,
        "internvl2.5-4b": 3.40e9,
    }[name]  # no LM head
    assert abs(counted - expected_total) / expected_total < 0.05


def test_processor_resizes_any_size_and_keeps_geometry():
    scene = SyntheticScene()
    pose = look_at([1.3, 0.2, 0.7], [0.5, 0.0, 0.0])
    K = intrinsics_from_fov(96, 128, np.deg2rad(55))
    rgb, depth = scene.render(K, pose, 96, 128)
    model = small_model()
    view = model.processor.view(
        {"rgb": rgb, "depth": depth, "K": K, "cam_to_base": pose}, (112, 112)
    )
    assert view.pixels.shape == (3, 112, 112) and view.points.shape == (8, 8, 3)
    K_native = resize_intrinsics(K, (96, 128), (112, 112))
    _, native = scene.render(K_native, pose, 112, 112)
    expected, mask = patch_points(native, K_native, pose, 14)
    both = mask & view.point_mask.numpy()
    error = np.linalg.norm(view.points.numpy() - expected, axis=-1)[both]
    assert both.sum() > 40
    assert np.median(error) < 0.005 and np.quantile(error, 0.9) < 0.03

    grey = np.tile((np.array(IMAGENET_MEAN) * 255).round().astype(np.uint8), (96, 128, 1))
    flat = model.processor.view(
        {"rgb": grey, "depth": depth, "K": K, "cam_to_base": pose}, (112, 112)
    )
    assert flat.pixels.abs().max() < 0.01


def test_bfloat16_forward(episode):
    model = small_model(views=("agentview", "wrist"))
    model = model.to(torch.bfloat16)
    inputs = model.processor.collate([make_sample(model, episode, 4, [1, 2])])
    out = model(inputs.to(dtype=torch.bfloat16))
    assert out.prediction.dtype == torch.bfloat16 and torch.isfinite(out.prediction).all()


def test_mismatched_prompt_is_a_clear_error(episode):
    model = small_model()
    sample = make_sample(model, episode, 5, [1, 2])
    sample.input_ids = model.processor.prompt_ids("pick", 1)
    with pytest.raises(ValueError, match="placeholders"):
        predict(model, [sample])


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"current_size": (100, 100)}, "current_size"),
        ({"temporal": "rotary"}, "temporal"),
        ({"num_frames": 30}, "num_frames"),
        ({"sampler": "random"}, "sampler"),
        ({"views": ()}, "views"),
        ({"chunk": 0}, "chunk"),
        ({"views": "front"}, "views"),
        ({"head_hidden": 0}, "head_hidden"),
        ({"fourier_bands": -1}, "fourier_bands"),
        ({"lambda_d": -1.0}, "lambda_d"),
        ({"direction_eps": 0.0}, "direction_eps"),
    ],
)
def test_bad_config(overrides, message):
    with pytest.raises(ValueError, match=message):
        FourDVLAConfig.from_preset("tiny", **overrides)
    with pytest.raises(ValueError, match="preset"):
        FourDVLAConfig.from_preset("internvl9")
