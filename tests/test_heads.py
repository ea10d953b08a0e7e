"""The action heads (``FourDVLAConfig.head``): OpenVLA's action tokens, the DDIM schedule, each
head fitting a few samples, the key/value-cached decoding, checkpoints, the policy, training."""

import json
import math

import numpy as np
import pytest
import torch
from helpers import make_episode, make_sample, small_model
from hypothesis import given
from hypothesis import strategies as st

from fourdvla.data.store import EpisodeStore
from fourdvla.model import FourDVLA, FourDVLAConfig
from fourdvla.model.ddim import DDIMSchedule, cosine_alpha_bar
from fourdvla.model.heads import ACTION_BINS, ActionPrefix, actions_to_bins, bins_to_actions
from fourdvla.policy import FourDVLAPolicy
from fourdvla.train import get_recipe, train

HEADS = ["mlp", "autoregressive", "diffusion"]
STEPS_DIFFUSION = 500
# Fast: one 56 x 56 view, no history; a chunk of two actions.
FAST_MODEL = {"num_frames": 1, "current_size": (56, 56), "chunk": 2, "head_hidden": 128}


def fast_model(head: str, **overrides) -> FourDVLA:
    return small_model(head=head, **{**FAST_MODEL, **overrides})


def predict(model, samples):
    with torch.no_grad():
        return model(model.processor.collate(samples)).prediction


@given(st.lists(st.floats(-1.5, 1.5), min_size=1, max_size=50))
def test_action_bins_round_trip_within_half_a_bin(values):
    x = torch.tensor(values, dtype=torch.float64)
    bins = actions_to_bins(x)
    assert bins.dtype == torch.long and bins.min() >= 0 and bins.max() <= ACTION_BINS - 1
    back = bins_to_actions(bins).double()
    assert (back - x.clamp(-1, 1)).abs().max() <= 1 / ACTION_BINS + 1e-6  # half of 2 / 256


def test_action_bins_are_256_equal_bins_on_the_last_token_ids():
    edges = torch.linspace(-1, 1, ACTION_BINS + 1, dtype=torch.float64)
    inside = (edges[:-1] + edges[1:]) / 2  # each bin's centre, by an independent computation
    np.testing.assert_array_equal(actions_to_bins(inside).numpy(), np.arange(ACTION_BINS))
    np.testing.assert_allclose(
        bins_to_actions(torch.arange(ACTION_BINS)).numpy(), inside, atol=1e-7
    )
    assert actions_to_bins(torch.tensor([-1.0, 1.0])).tolist() == [0, ACTION_BINS - 1]

    model = fast_model("autoregressive")
    vocab = model.processor.tokenizer.vocab_size
    ids = model.action_head.token_ids(torch.arange(ACTION_BINS))
    # OpenVLA's order: the lowest bin is the vocabulary's last id.
    assert ids[0] == vocab - 1 and ids[-1] == vocab - ACTION_BINS
    assert sorted(ids.tolist()) == list(range(vocab - ACTION_BINS, vocab))


def test_the_cosine_schedule_against_its_closed_form():
    steps = 100
    alpha_bar = cosine_alpha_bar(steps).numpy()

    def f(s):
        return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

    # The product of 1 - beta telescopes to f((t + 1) / T) / f(0) while no beta is capped.
    expected = np.array([f((t + 1) / steps) / f(0) for t in range(steps - 1)])
    np.testing.assert_allclose(alpha_bar[:-1], expected, rtol=1e-9)
    assert alpha_bar[-1] < 1e-4 and np.all(np.diff(alpha_bar) < 0)
    assert DDIMSchedule(steps).timesteps(10) == [99, 89, 79, 69, 59, 49, 39, 29, 19, 9, -1]
    assert DDIMSchedule(steps).timesteps(steps) == [*range(99, -1, -1), -1]
    with pytest.raises(ValueError, match="inference_steps"):
        DDIMSchedule(steps).timesteps(101)


def gaussian_noise_predictor(schedule: DDIMSchedule, mean: float, std: float):
    """The exact eps^ = E[eps | x_t] for data x_0 ~ N(mean, std^2), in closed form."""

    def predict(x, t):
        a = schedule.alpha_bar[t][:, None].double()
        variance = a * std**2 + 1 - a
        return ((1 - a).sqrt() * (x.double() - a.sqrt() * mean) / variance).float()

    return predict


def test_ddim_transports_gaussian_noise_onto_gaussian_data():
    """With the exact noise predictor of N(mean, std^2) data, DDIM with all T steps follows the
    probability-flow ODE, whose solution maps x_T to mean + std z, z = (x_T - sqrt(a_T) mean) /
    sqrt(a_T std^2 + 1 - a_T): its error shrinks as 1 / steps (a first-order solver)."""
    mean, std = 0.3, 0.2
    noise = torch.randn(4000, 1, generator=torch.Generator().manual_seed(0))

    def error(steps: int, inference_steps: int) -> tuple[float, torch.Tensor]:
        schedule = DDIMSchedule(steps)
        a = schedule.alpha_bar[-1].double()
        exact = mean + std * (noise.double() - a.sqrt() * mean) / (a * std**2 + 1 - a).sqrt()
        predictor = gaussian_noise_predictor(schedule, mean, std)
        sample = schedule.sample(predictor, noise, inference_steps, clip=None).double()
        return float((sample - exact).abs().mean()), sample

    full, sample = error(100, 100)
    assert full < 0.01
    assert abs(sample.mean() - mean) < 0.005 and abs(sample.std() - std) < 0.01
    assert error(100, 10)[0] > 5 * full and error(1000, 1000)[0] < full / 5

    schedule = DDIMSchedule(100)
    # A point mass is recovered from any noise in any number of steps, exactly but for float32
    # rounding (amplified by 1 / sqrt(alpha_bar) ~ 300 at the noisiest step).
    point = gaussian_noise_predictor(schedule, mean, 0.0)
    for steps in (1, 10, 100):
        torch.testing.assert_close(
            schedule.sample(point, noise, steps), torch.full_like(noise, mean), atol=1e-3, rtol=0
        )


def fixed_samples(model, episode, seed=0):
    """Four samples of the episode with random targets (gripper 0 / 1) and their targets."""
    rng = np.random.default_rng(seed)
    targets = rng.uniform(-1, 1, (4, model.config.chunk, 7)).astype(np.float32)
    targets[..., 6] = rng.integers(0, 2, (4, model.config.chunk))
    steps = (2, 5, 8, 11)
    samples = [
        make_sample(model, episode, t, [], actions=torch.from_numpy(a))
        for t, a in zip(steps, targets, strict=True)
    ]
    return samples, [make_sample(model, episode, t, []) for t in steps], targets


@pytest.mark.parametrize(
    ("head", "steps", "drop", "tolerance"),
    [("mlp", 150, 10, 0.1), ("autoregressive", 200, 50, 1 / ACTION_BINS + 1e-6)],
)
def test_a_head_overfits_a_handful_of_samples(episode, head, steps, drop, tolerance):
    torch.manual_seed(0)
    model = fast_model(head)
    samples, queries, targets = fixed_samples(model, episode)
    inputs = model.processor.collate(samples)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    model.train()
    losses = []
    for _ in range(steps):
        out = model(inputs)
        optimizer.zero_grad()
        out.loss.backward()
        optimizer.step()
        losses.append(float(out.loss.detach()))
    assert {"loss", "translation", "rotation", "gripper"} <= set(out.losses)
    assert np.mean(losses[-5:]) < losses[0] / drop, (losses[0], losses[-5:])
    prediction = predict(model.eval(), queries).numpy()
    assert np.abs(prediction[..., :6] - targets[..., :6]).max() < tolerance
    np.testing.assert_array_equal(prediction[..., 6] > 0, targets[..., 6] == 1)


def capture_prefix(model, samples) -> ActionPrefix:
    """The ActionPrefix the model's forward hands its head (the head's predict is wrapped)."""
    captured = []
    original = model.action_head.predict

    def spy(prefix):
        captured.append(prefix)
        return original(prefix)

    model.action_head.predict = spy
    try:
        predict(model, samples)
    finally:
        del model.action_head.predict
    return captured[0]


@pytest.mark.slow  # 500 steps of 64 prompts: about 7 minutes on this busy 2-core machine
def test_the_diffusion_head_overfits_a_handful_of_samples(episode):
    """The head and the language model on the prompts the model builds for four samples (the
    vision side fixed: diffusion needs many more steps than regression, and each is then cheap),
    each sample drawn with 16 noise levels per step; DDIM then samples the targets back from
    fresh noise."""
    torch.manual_seed(0)
    model = fast_model("diffusion", chunk=1, head_hidden=256)
    _, queries, targets = fixed_samples(model, episode)
    prefix = capture_prefix(model, queries)
    head = model.action_head.train()
    language_model = prefix.language_model.train()
    draws = 16
    training = ActionPrefix(
        prefix.embeds.repeat(draws, 1, 1), prefix.attention.repeat(draws, 1), prefix.language_model
    )
    repeated = torch.from_numpy(targets).repeat(draws, 1, 1)
    optimizer = torch.optim.AdamW([*head.parameters(), *language_model.parameters()], lr=2e-3)
    losses = []
    for _ in range(STEPS_DIFFUSION):
        _, terms = head.loss(training, repeated)
        optimizer.zero_grad()
        terms["loss"].backward()
        optimizer.step()
        losses.append(float(terms["loss"].detach()))
    # Measured: 0.99 -> 0.043, then errors of 0.052 on average, 0.144 at most.
    assert np.mean(losses[-20:]) < np.mean(losses[:5]) / 10, (losses[:5], losses[-20:])
    with torch.no_grad():
        language_model.eval()
        prediction = head.eval().predict(prefix).numpy()
    error = np.abs(prediction[..., :6] - targets[..., :6])
    assert error.mean() < 0.1 and error.max() < 0.3, error
    np.testing.assert_array_equal(prediction[..., 6] > 0, targets[..., 6] == 1)


def test_greedy_decoding_with_the_cache_matches_decoding_without(episode):
    model = small_model(head="autoregressive", chunk=2)
    samples = [make_sample(model, episode, 7, [2, 5]), make_sample(model, episode, 1, [])]
    prediction = predict(model, samples)
    head = model.action_head

    prefix = capture_prefix(model, samples)
    with torch.no_grad():  # recompute the whole sequence for every token
        bins = torch.zeros(2, 0, dtype=torch.long)
        for _ in range(2 * 7):
            appended = prefix.embed(head.token_ids(bins)) if bins.shape[1] else None
            hidden = prefix.hidden_states(appended)[:, -1]
            bins = torch.cat([bins, head.logits(hidden).argmax(-1, keepdim=True)], dim=1)
    torch.testing.assert_close(prediction, bins_to_actions(bins).view(2, 2, 7), atol=0, rtol=0)
    # Left padding changes nothing: the shorter prompt decodes alone to the same actions.
    torch.testing.assert_close(predict(model, samples[1:]), prediction[1:], atol=0, rtol=0)


@pytest.mark.parametrize("head", HEADS)
def test_a_checkpoint_round_trip_gives_identical_predictions(episode, head, tmp_path):
    model = fast_model(head, seed=1)
    samples = [make_sample(model, episode, t, []) for t in (3, 9)]
    torch.manual_seed(5)  # the diffusion head's noise
    before = predict(model, samples)
    model.save_pretrained(tmp_path)
    assert json.loads((tmp_path / "config.json").read_text())["head"] == head
    loaded = FourDVLA.from_pretrained(tmp_path)
    assert type(loaded.action_head) is type(model.action_head)
    torch.manual_seed(5)
    torch.testing.assert_close(predict(loaded, samples), before, atol=0, rtol=0)


def test_a_config_from_before_the_heads_loads_as_the_mlp_head(tmp_path):
    model = fast_model("mlp")
    model.save_pretrained(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    for name in ("head", "diffusion_steps", "diffusion_inference_steps", "proprio", "proprio_dim"):
        del config[name]
    (tmp_path / "config.json").write_text(json.dumps(config))
    loaded = FourDVLA.from_pretrained(tmp_path)
    assert loaded.config.head == "mlp" and not loaded.config.proprio
    for name, tensor in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], tensor), name


def test_bad_head_settings_are_refused():
    with pytest.raises(ValueError, match="head: 'transformer' is not one of"):
        FourDVLAConfig.from_preset("tiny", head="transformer")
    with pytest.raises(ValueError, match=r"diffusion_inference_steps: must be in 1\.\.20"):
        FourDVLAConfig.from_preset("tiny", diffusion_steps=20, diffusion_inference_steps=50)


@pytest.mark.parametrize("head", HEADS)
def test_every_head_runs_in_the_policy(episode, head):
    model = fast_model(head, views=("agentview", "wrist"), num_frames=3, diffusion_steps=20)
    policy = FourDVLAPolicy(model, execute=2)
    actions = np.stack([policy.act(obs) for obs in episode])
    assert actions.shape == (len(episode), 7) and np.isfinite(actions).all()
    assert set(np.unique(actions[:, 6])) <= {0.0, 1.0}
    if head == "autoregressive":  # bin centres; no action statistics: normalised units
        bins = (actions[:, :6] + 1) * ACTION_BINS / 2 - 0.5
        np.testing.assert_allclose(bins, bins.round(), atol=1e-3)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    store = EpisodeStore(tmp_path_factory.mktemp("heads") / "store", create=True)
    for i in range(2):
        store.write(f"ep{i}", make_episode(steps=8, seed=i, views=("agentview",)))
    return store


TRAIN = [
    "batch_size=4",
    "num_workers=0",
    "checkpoint_every=2",
    "max_steps=2",
    "model.views=agentview",
    "model.num_frames=2",
    "model.chunk=2",
    "model.head_hidden=64",
]


@pytest.mark.parametrize("head", HEADS)
def test_two_training_steps_with_a_head_override(store, tmp_path, head):
    recipe = get_recipe("demo-cpu").override([*TRAIN, f"model.head={head}"])
    train(recipe, store.root, tmp_path, progress=False)
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert len(records) == 2
    assert all(np.isfinite(r[k]) for r in records for k in ("loss", "translation", "gripper"))
    model = FourDVLA.from_pretrained(tmp_path / "model")
    assert model.config.head == head and model.config.chunk == 2
    action = FourDVLAPolicy(model).step(make_obs(store))
    assert action.shape == (2, 7) and np.isfinite(action).all()


def make_obs(store) -> dict:
    """The first step of the store's first episode as an observation."""
    with store.open("ep0") as reader:
        return {
            "instruction": reader.instruction,
            "cameras": {"agentview": reader.frame("agentview", 0)},
        }


def test_the_server_serves_an_autoregressive_model_that_reads_the_state(episode):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy
    from served import Served  # the serve extra

    model = fast_model("autoregressive", views=("agentview",), proprio=True, proprio_dim=3)
    obs = {k: episode[4][k] for k in ("instruction", "state")}
    obs["cameras"] = {"agentview": episode[4]["cameras"]["agentview"]}
    expected = FourDVLAPolicy(model).step(obs)
    with Served(model, max_message_bytes=4 << 20, max_image_side=512, max_wait_ms=20) as running:
        client = WebsocketClientPolicy(host="127.0.0.1", port=running.config.port)
        served = client.infer(obs)["actions"]
    np.testing.assert_allclose(served, expected, atol=1e-6)


def test_every_head_is_registered_under_the_name_the_config_accepts():
    from fourdvla.model import configuration, heads

    assert set(heads.HEADS) == set(configuration.HEADS)
    for name, cls in heads.HEADS.items():
        config = configuration.FourDVLAConfig.from_preset("tiny", head=name, chunk=2)
        head = heads.build_action_head(config, 64, 300)
        assert isinstance(head, cls) and isinstance(head, heads.ActionHead)
        assert cls.describe(config)  # what the model card says of it
