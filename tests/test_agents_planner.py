"""Visual planner, its samplers, the low-level heads, the action normaliser and the EMA
(`agents.planner`, `agents.samplers`, `agents.low_level`, `agents.normalizer`, `agents.ema`),
at the `cpu-tiny` preset, on synthetic images and random conditioning tokens."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from agents.ema import make_ema
from agents.low_level import LowLevelConfig, LowLevelPolicy
from agents.normalizer import ActionNormalizer
from agents.planner import (PRESETS, OptimConfig, PlannerConfig, VisualPlanner, forward_backward_batch,
                            images_to_model, make_lr_scheduler, make_optimizer, model_to_images,
                            planner_condition)
from agents.samplers import SAMPLERS, make_scheduler
from agents.sampling import sample

L_TOKENS = 5


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread):
    """Every test here runs on one torch thread (see conftest)."""


def scene(size: int, row: int, col: int, side: int) -> torch.Tensor:
    """(1, 2, 3, size, size) uint8: a red square in the front view, a blue one (transposed) in the top view."""
    x = torch.full((1, 2, 3, size, size), 100, dtype=torch.uint8)
    x[0, 0, :, row:row + side, col:col + side] = torch.tensor([220, 40, 40], dtype=torch.uint8)[:, None, None]
    x[0, 1, :, col:col + side, row:row + side] = torch.tensor([40, 40, 220], dtype=torch.uint8)[:, None, None]
    return x


def condition(cfg: PlannerConfig, batch: int, seed: int = 0):
    """Random prompt tokens with padding and a random z_align, as `planner_condition` joins them."""
    g = torch.Generator().manual_seed(seed)
    prompt = torch.randn(batch, L_TOKENS, cfg.embed_dim, generator=g)
    mask = torch.ones(batch, L_TOKENS, dtype=torch.bool)
    mask[:, 3:] = False
    return planner_condition(prompt, mask, torch.randn(batch, cfg.embed_dim, generator=g))


def random_images(batch: int, size: int, seed: int = 0) -> torch.Tensor:
    return torch.randint(0, 256, (batch, 2, 3, size, size), dtype=torch.uint8,
                         generator=torch.Generator().manual_seed(seed))


def mse(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a.float() - b.float()) / 127.5).pow(2).mean().item()


def train(model, batch: dict, steps: int, cfg: OptimConfig, seed: int | None = 0) -> list[dict]:
    """AdamW steps on one batch; with a `seed`, every step draws the same noise and timesteps."""
    optimizer = make_optimizer(model, cfg)
    scheduler = make_lr_scheduler(optimizer, cfg)
    generator = torch.Generator().manual_seed(0)
    infos = []
    for _ in range(steps):
        if seed is not None:
            generator.manual_seed(seed)
        loss, info = model(**batch, generator=generator)
        assert torch.isfinite(loss)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        scheduler.step()
        infos.append(info)
    return infos


# ------------------------------------------------------------------------------------ configs


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_presets_build_and_round_trip_through_json(preset):
    planner, low = PlannerConfig.from_preset(preset), LowLevelConfig.from_preset(preset)
    for cfg in (planner, low):
        again = type(cfg).from_dict(json.loads(json.dumps(cfg.to_dict())))
        assert again == cfg
    if preset.startswith("cpu"):
        assert max(planner.attention_resolutions) <= 16  # DESIGN §2: CPU configs keep attention <= 16x16
    assert planner.optim.ema_decay == 0.999 and planner.guidance_scale == 2.0


def test_configs_refuse_unknown_keys_and_bad_values():
    with pytest.raises(ValueError, match="unknown keys.*'image_sise'"):
        PlannerConfig.from_dict({"image_sise": 32})
    with pytest.raises(ValueError, match="unknown keys.*'momentum'"):
        PlannerConfig.from_dict({"optim": {"momentum": 0.9}})
    with pytest.raises(ValueError, match=r"PlannerConfig\.attention_levels"):
        PlannerConfig(block_out_channels=(16, 32, 64), attention_levels=(False, True))
    with pytest.raises(ValueError, match=r"PlannerConfig\.p_uncond"):
        PlannerConfig(p_uncond=1.5)
    with pytest.raises(ValueError, match=r"PlannerConfig\.prediction_type"):
        PlannerConfig(prediction_type="x0")
    with pytest.raises(ValueError, match=r"OptimConfig\.lr"):
        OptimConfig(lr=0)
    with pytest.raises(ValueError, match=r"LowLevelConfig\.head"):
        LowLevelConfig(head="mlp")
    with pytest.raises(ValueError, match=r"LowLevelConfig\.patch_size"):
        LowLevelConfig(image_size=32, patch_size=5)


def test_optimizer_decays_only_matrices_and_warms_up():
    cfg = OptimConfig(lr=1e-3, warmup_steps=4, weight_decay=0.01)
    planner = VisualPlanner(PlannerConfig.from_preset("cpu-tiny", grounding_maps=False))
    optimizer = make_optimizer(planner, cfg)
    decay, no_decay = optimizer.param_groups
    assert decay["weight_decay"] == 0.01 and no_decay["weight_decay"] == 0.0
    assert all(p.ndim >= 2 for p in decay["params"]) and all(p.ndim < 2 for p in no_decay["params"])
    scheduler = make_lr_scheduler(optimizer, cfg)
    lrs = []
    for _ in range(6):
        lrs.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    assert lrs == pytest.approx([0, 2.5e-4, 5e-4, 7.5e-4, 1e-3, 1e-3])


def test_agents_sources_never_import_tasks():
    for name in ("planner", "samplers", "sampling", "low_level", "normalizer", "ema"):
        source = (Path(__file__).parents[1] / "agents" / f"{name}.py").read_text()
        assert not re.search(r"^\s*(from|import)\s+tasks\b", source, re.M), name


# ------------------------------------------------------------------------------------ planner


def test_images_stack_views_as_channels_and_round_trip():
    x = random_images(2, 8)
    z = images_to_model(x)
    assert z.shape == (2, 6, 8, 8) and z.min() >= -1 and z.max() <= 1
    assert torch.equal(z[:, 3:], images_to_model(x[:, 1:2].repeat(1, 2, 1, 1, 1))[:, 3:])
    assert torch.equal(model_to_images(z, views=2), x)


def test_condition_drop_uses_the_learned_null_token():
    cfg = PlannerConfig.from_preset("cpu-tiny", grounding_maps=False)
    planner = VisualPlanner(cfg)
    tokens, mask = condition(cfg, 2)
    assert tokens.shape == (2, L_TOKENS + 1, cfg.embed_dim) and mask[:, -1].all()  # z_align is last, attended
    hidden, kept = planner.encode_condition(tokens, mask, drop=torch.tensor([False, True]))
    assert torch.equal(kept[0], mask[0]) and kept[1].tolist() == [True] + [False] * L_TOKENS
    assert torch.equal(hidden[1, 0], planner.null_token)
    assert torch.equal(hidden[0], planner.encode_condition(tokens, mask)[0][0])


def test_planner_loss_falls_in_both_directions():
    cfg = PlannerConfig.from_preset("cpu-tiny", grounding_maps=False)
    torch.manual_seed(0)
    planner = VisualPlanner(cfg)
    x_prev, x_cur = scene(32, 2, 2, 10), scene(32, 18, 20, 10)
    tokens, mask = condition(cfg, 1)
    batch = forward_backward_batch(x_prev.repeat(2, 1, 1, 1, 1), x_cur.repeat(2, 1, 1, 1, 1),
                                   tokens.repeat(2, 1, 1), mask.repeat(2, 1))
    assert batch["direction"].tolist() == [0, 0, 1, 1]
    infos = train(planner, batch, 30, cfg.optim)
    first, last = infos[0], infos[-1]
    assert first["loss"] == pytest.approx(first["loss_forward"] + first["loss_backward"])
    for key in ("loss_forward", "loss_backward"):
        assert last[key] < 0.5 * first[key], (key, first[key], last[key])


def test_forward_and_backward_directions_are_told_apart():
    cfg = PlannerConfig.from_preset("cpu-tiny", grounding_maps=False)
    planner = VisualPlanner(cfg)
    with torch.no_grad():
        planner.unet.class_embedding.weight[1].add_(1.0)
    hidden, mask = planner.encode_condition(*condition(cfg, 1))
    x = torch.zeros(1, 6, 32, 32)
    eps = [planner.predict(x, torch.tensor([10]), x, hidden, mask, torch.tensor([d])) for d in (0, 1)]
    assert not torch.allclose(eps[0], eps[1])


# ----------------------------------------------------------------------------------- samplers


@pytest.mark.parametrize("target_kind", ["image", "residual"])
@pytest.mark.parametrize("prediction_type", ["epsilon", "v_prediction", "sample"])
@pytest.mark.parametrize("sampler", SAMPLERS.names())
def test_samplers_recover_the_target_from_an_exact_model(sampler, prediction_type, target_kind):
    """With the exact model of a one-image data set, the loop (timesteps, scaling, step) lands on it;
    a residual-target planner lands on x_cond + the change."""
    cfg = PlannerConfig.from_preset("cpu-tiny", grounding_maps=False, prediction_type=prediction_type, target=target_kind)
    planner = VisualPlanner(cfg)
    target, x_cond = random_images(1, 32), random_images(1, 32, seed=1)
    x0 = planner.to_target(images_to_model(target), images_to_model(x_cond))
    if target_kind == "residual":
        assert not torch.equal(x0, images_to_model(target))
    alphas = planner.noise_scheduler.alphas_cumprod

    def exact(x_t, t, *_):
        a = alphas[int(t)]
        eps = (x_t - a.sqrt() * x0) / (1 - a).sqrt()
        return {"epsilon": eps, "v_prediction": a.sqrt() * eps - (1 - a).sqrt() * x0, "sample": x0}[prediction_type]

    planner.predict = exact
    out = sample(planner, x_cond, *condition(cfg, 1), sampler=sampler, steps=8,
                 guidance_scale=1.0, generator=torch.Generator().manual_seed(0))
    assert (out.int() - target.int()).abs().max() <= 1


@pytest.mark.parametrize("sampler", SAMPLERS.names())
def test_samplers_return_uint8_images_deterministically(sampler):
    cfg = PlannerConfig.from_preset("cpu-tiny", grounding_maps=False)
    planner = VisualPlanner(cfg).eval()
    x_cond = random_images(2, 32)
    tokens, mask = condition(cfg, 2)

    def draw(seed):
        return sample(planner, x_cond, tokens, mask, sampler=sampler, steps=6,
                      generator=torch.Generator().manual_seed(seed))

    out = draw(0)
    assert out.dtype == torch.uint8 and out.shape == x_cond.shape
    assert torch.equal(out, draw(0)) and not torch.equal(out, draw(1))
    assert SAMPLERS.get("ddim").default_steps == 50  # the paper's sampler


def test_guidance_scale_one_is_the_conditional_model():
    cfg = PlannerConfig.from_preset("cpu-tiny", grounding_maps=False)
    planner = VisualPlanner(cfg).eval()
    x_cond = random_images(2, 32)
    tokens, mask = condition(cfg, 2)
    steps = 5

    def draw(scale):
        return sample(planner, x_cond, tokens, mask, sampler="ddim", steps=steps, guidance_scale=scale,
                      generator=torch.Generator().manual_seed(0))

    # The conditional model alone, stepped by hand.
    scheduler = make_scheduler(cfg, "ddim")
    scheduler.set_timesteps(steps)
    generator = torch.Generator().manual_seed(0)
    x = torch.randn((2, 6, 32, 32), generator=generator)
    hidden, kept = planner.encode_condition(tokens, mask)
    with torch.no_grad():
        for t in scheduler.timesteps:
            eps = planner.predict(x, t, images_to_model(x_cond), hidden, kept, torch.zeros(2, dtype=torch.long))
            x = scheduler.step(eps, t, x, generator=generator).prev_sample
    reference = model_to_images(planner.from_target(x, images_to_model(x_cond)), views=2)

    guided_once = draw(1.0)
    assert torch.equal(guided_once, reference)
    with torch.no_grad():
        planner.null_token.add_(1.0)  # touches only the unconditional branch
    assert torch.equal(draw(1.0), guided_once)
    assert not torch.equal(draw(2.0), guided_once)


# --------------------------------------------------------------------------- overfit one pair


def overfit_one_pair(size: int, steps: int, prediction_type: str, samplers: dict[str, int],
                     target: str = "image") -> dict[str, tuple]:
    """Train on one (x_{i-1}, x_i) pair, forward direction, then sample x_i from x_{i-1} with each
    sampler (name: steps); return {sampler: (MSE(sample, x_i), MSE(x_{i-1}, x_i))}."""
    side = size * 3 // 8
    x_prev, x_cur = scene(size, 1, 1, side), scene(size, size - side - 1, size - side - 1, side)
    cfg = PlannerConfig.from_preset("cpu-tiny", grounding_maps=False, image_size=size, prediction_type=prediction_type, target=target,
                                    optim=dict(lr=3e-3, warmup_steps=10, total_steps=steps, batch_size=16))
    torch.manual_seed(0)
    planner = VisualPlanner(cfg)
    tokens, mask = condition(cfg, 1)
    b = cfg.optim.batch_size
    batch = dict(x_cond=x_prev.expand(b, -1, -1, -1, -1), x_target=x_cur.expand(b, -1, -1, -1, -1),
                 cond_tokens=tokens.expand(b, -1, -1), cond_mask=mask.expand(b, -1),
                 direction=torch.zeros(b, dtype=torch.long))
    train(planner, batch, steps, cfg.optim, seed=None)
    planner.eval()
    results = {}
    for sampler, sample_steps in samplers.items():
        out = sample(planner, x_prev, tokens, mask, sampler=sampler, steps=sample_steps,
                     generator=torch.Generator().manual_seed(1))
        results[sampler] = (mse(out, x_cur), mse(x_prev, x_cur))
    return results


def test_overfit_one_pair_quick():
    """The fast variant: 16 px and v-prediction, which converges in far fewer steps than epsilon
    (the image target, as the paper)."""
    for sampler, (got, baseline) in overfit_one_pair(16, 120, "v_prediction", {"ddim": 10, "dpm++": 10}).items():
        assert got < baseline, (sampler, got, baseline)


def test_overfit_one_pair_residual_x0():
    """The CPU presets' parameterisation: the change x_i - x_(i-1), predicted as x_0 ("sample")."""
    # 60 steps: the error is 8 % of the copy's there (2 % after 120)
    for sampler, (got, baseline) in overfit_one_pair(16, 60, "sample", {"ddim": 10, "dpm++": 10},
                                                     target="residual").items():
        assert got < 0.5 * baseline, (sampler, got, baseline)


def test_change_weight_weights_the_pixels_that_change(monkeypatch):
    """`change_weight` w: the moved square's old and new pixels (both views) weigh 1 + w, the rest 1;
    with a model that predicts r = 0 the loss is the weighted mean of r^2."""
    x_prev, x_next = scene(32, 4, 4, 5), scene(32, 18, 20, 5)
    tokens, mask = condition(PlannerConfig.from_preset("cpu-tiny", grounding_maps=False), 1)
    losses = {}
    for w in (0.0, 9.0):
        cfg = PlannerConfig.from_preset("cpu-tiny", grounding_maps=False, prediction_type="sample", target="residual", change_weight=w)
        model = VisualPlanner(cfg)
        monkeypatch.setattr(model, "predict", lambda x_t, *rest: torch.zeros_like(x_t))
        losses[w], info = model(x_prev, x_next, tokens, mask, torch.zeros(1, dtype=torch.long))
        assert info["loss_copy"] == pytest.approx(losses[w].item(), rel=1e-6)   # r = 0 is the copy
    weights = VisualPlanner(cfg).change_weights(images_to_model(x_next), images_to_model(x_prev))
    changed = weights[0] > 1
    assert set(weights.unique().tolist()) == {1.0, 10.0}
    assert changed.sum().item() == 2 * 2 * 25 * 3           # 2 views x (old + new place) x 5x5 px x 3 colours
    assert changed[:3, 4, 4].all() and changed[:3, 18, 20].all() and not changed[:3, 0, 0].any()
    residual_sq = ((images_to_model(x_next) - images_to_model(x_prev)) / 2).pow(2)
    assert losses[0.0].item() == pytest.approx(residual_sq.mean().item(), rel=1e-5)
    assert losses[9.0].item() == pytest.approx((weights * residual_sq).sum().item() / weights.sum().item(), rel=1e-5)
    assert losses[9.0] > 5 * losses[0.0]
    with pytest.raises(ValueError, match="change_weight"):
        PlannerConfig.from_preset("cpu-tiny", grounding_maps=False, change_weight=-1.0)


def test_change_weight_falls_geometrically_over_the_stage_when_scheduled():
    planner = VisualPlanner(PlannerConfig.from_preset("cpu-tiny", grounding_maps=False, change_weight=100.0, change_weight_end=2.0))
    weights = []
    for progress in (0.0, 0.5, 1.0, 2.0):
        planner.training_progress = progress
        weights.append(planner.change_weight_now())
    assert weights == pytest.approx([100.0, math.sqrt(200.0), 2.0, 2.0])
    planner.training_progress = 0.5
    x_prev, x_next = scene(32, 4, 4, 5), scene(32, 18, 20, 5)
    assert planner.change_weights(images_to_model(x_next), images_to_model(x_prev)).unique().tolist() == \
        pytest.approx([1.0, 1.0 + math.sqrt(200.0)])
    assert VisualPlanner(PlannerConfig.from_preset("cpu-tiny", grounding_maps=False, change_weight=9.0)).change_weight_now() == 9.0
    with pytest.raises(ValueError, match="change_weight_end"):
        PlannerConfig.from_preset("cpu-tiny", grounding_maps=False, change_weight=0.0, change_weight_end=2.0)


def test_zero_init_output_starts_as_the_copy_baseline_and_still_learns():
    """`zero_init_output`: an untrained residual planner samples x_(i-1) exactly; one AdamW step
    moves it off zero (the last convolution gets a gradient), and training then beats the copy."""
    x_prev, x_next = scene(16, 1, 1, 6), scene(16, 9, 9, 6)
    tokens, mask = condition(PlannerConfig.from_preset("cpu-tiny", grounding_maps=False), 1)
    outputs = {}
    for zero_init in (False, True):
        cfg = PlannerConfig.from_preset("cpu-tiny", grounding_maps=False, image_size=16, prediction_type="sample", target="residual",
                                        zero_init_output=zero_init)
        torch.manual_seed(0)
        outputs[zero_init] = sample(VisualPlanner(cfg), x_prev, tokens, mask, sampler="ddim", steps=4,
                                    generator=torch.Generator().manual_seed(1))
    assert torch.equal(outputs[True], x_prev)
    assert not torch.equal(outputs[False], x_prev)

    torch.manual_seed(0)
    planner = VisualPlanner(cfg)
    optim = OptimConfig(lr=3e-3, warmup_steps=10, total_steps=60, batch_size=16)
    b = optim.batch_size
    batch = dict(x_cond=x_prev.expand(b, -1, -1, -1, -1), x_target=x_next.expand(b, -1, -1, -1, -1),
                 cond_tokens=tokens.expand(b, -1, -1), cond_mask=mask.expand(b, -1),
                 direction=torch.zeros(b, dtype=torch.long))
    first = train(planner, batch, 2, optim)[0]
    assert first["loss"] == pytest.approx(first["loss_copy"], rel=1e-6)
    assert planner.unet.conv_out.weight.abs().sum() > 0
    last = train(planner, batch, 58, optim, seed=None)[-20:]  # loss 6 % of the copy's, error 3 %
    assert sum(i["loss"] for i in last) < 0.5 * sum(i["loss_copy"] for i in last)
    planner.eval()
    got = sample(planner, x_prev, tokens, mask, sampler="ddim", steps=10, generator=torch.Generator().manual_seed(1))
    assert mse(got, x_next) < 0.5 * mse(x_prev, x_next)


@pytest.mark.slow
def test_overfit_one_pair_epsilon():
    """The default parameterisation (epsilon), sampled as the paper does (DDIM 50), at 16 px: at
    32 px 800 steps are not enough (MSE 0.124 against 0.125), and DPM-Solver++ is worse than
    DDIM on an undertrained epsilon model (it rebuilds the noise from the clipped x_0)."""
    for sampler, (got, baseline) in overfit_one_pair(16, 800, "epsilon", {"ddim": 50}).items():
        assert got < 0.75 * baseline, (sampler, got, baseline)


# -------------------------------------------------------------------------------- checkpoints


def test_planner_save_load_gives_identical_outputs(tmp_path):
    cfg = PlannerConfig.from_preset("cpu-tiny", grounding_maps=False)
    planner = VisualPlanner(cfg).eval()
    with torch.no_grad():
        planner.null_token.add_(0.5)
    planner.save_pretrained(tmp_path / "planner")
    assert json.loads((tmp_path / "planner" / "config.json").read_text()) == json.loads(json.dumps(cfg.to_dict()))
    loaded = VisualPlanner.from_pretrained(tmp_path / "planner").eval()
    x_cond = random_images(1, 32)
    tokens, mask = condition(cfg, 1)
    outs = [sample(m, x_cond, tokens, mask, sampler="dpm++", steps=4, generator=torch.Generator().manual_seed(0))
            for m in (planner, loaded)]
    assert torch.equal(outs[0], outs[1])


@pytest.mark.parametrize("head", ["gcbc", "dp"])
def test_low_level_save_load_gives_identical_actions(tmp_path, head):
    policy, batch = fitted_policy(head)
    policy.save_pretrained(tmp_path / head)
    weights = load_file(str(tmp_path / head / "model.safetensors"))
    assert torch.equal(weights["normalizer.low"], policy.normalizer.low)  # the normaliser lives in the checkpoint
    loaded = LowLevelPolicy.from_pretrained(tmp_path / head).eval()
    policy.eval()
    args = (batch["obs_rgb"], batch["goal_rgb"], batch["end_effector"])
    acts = [m.act(*args, generator=torch.Generator().manual_seed(0)) for m in (policy, loaded)]
    assert torch.equal(acts[0], acts[1])


# ------------------------------------------------------------------------------- low level


def primitive_actions(n: int, seed: int = 0) -> torch.Tensor:
    """(n, 6) pick-place primitives: x in [0.3, 0.7], y in [-0.25, 0.25], yaw in (-pi, pi]."""
    g = torch.Generator().manual_seed(seed)
    low = torch.tensor([0.3, -0.25, -math.pi, 0.3, -0.25, -math.pi])
    high = torch.tensor([0.7, 0.25, math.pi, 0.7, 0.25, math.pi])
    return low + (high - low) * torch.rand(n, 6, generator=g)


def fitted_policy(head: str, batch_size: int = 6, encoder: str = "conv-keypoints"):
    torch.manual_seed(0)
    policy = LowLevelPolicy(LowLevelConfig.from_preset("cpu-tiny", head=head, encoder=encoder))
    actions = primitive_actions(batch_size)
    policy.normalizer.fit(actions)
    batch = dict(obs_rgb=random_images(batch_size, 32, seed=1), goal_rgb=random_images(batch_size, 32, seed=2),
                 end_effector=torch.tensor([0, 1] * (batch_size // 2)), action=actions)
    return policy, batch


@pytest.mark.parametrize("mode", ["minmax", "meanstd"])
def test_normalizer_round_trips_actions(mode):
    actions = primitive_actions(64)
    normalizer = ActionNormalizer(mode=mode)
    with pytest.raises(RuntimeError, match="not fitted"):
        normalizer.normalize(actions)
    normalizer.fit(actions)
    z = normalizer.normalize(actions)
    assert z.shape == (64, 8)
    if mode == "minmax":
        assert z.min() >= -1 - 1e-6 and z.max() <= 1 + 1e-6
    back = normalizer.denormalize(z)
    positions = [0, 1, 3, 4]
    assert torch.allclose(back[:, positions], actions[:, positions], atol=1e-5)
    yaw_error = torch.remainder(back[:, [2, 5]] - actions[:, [2, 5]] + math.pi, 2 * math.pi) - math.pi
    assert yaw_error.abs().max() < 1e-5
    # yaw -pi and +pi are the same angle, and normalise the same
    assert torch.allclose(normalizer.normalize(torch.tensor([[0.5, 0, -math.pi, 0.5, 0, 0]]))[:, 2:4],
                          normalizer.normalize(torch.tensor([[0.5, 0, math.pi, 0.5, 0, 0]]))[:, 2:4], atol=1e-6)
    restored = ActionNormalizer(mode=mode)
    restored.load_state_dict(normalizer.state_dict())
    assert torch.equal(restored.normalize(actions), z)


def test_normalizer_constant_dimension_and_clamping():
    actions = primitive_actions(16)
    actions[:, 1] = 0.1
    normalizer = ActionNormalizer().fit(actions)
    assert torch.isfinite(normalizer.normalize(actions)).all()
    far = normalizer.denormalize(torch.full((1, 8), 5.0))
    assert far[0, 0] == pytest.approx(actions[:, 0].max().item()) and far[0, 1] == pytest.approx(0.1)


@pytest.mark.parametrize("encoder", ["conv-keypoints", "cross-attention"])
@pytest.mark.parametrize("head", ["gcbc", "dp"])
def test_low_level_loss_falls(head, encoder):
    policy, batch = fitted_policy(head, encoder=encoder)
    infos = train(policy, batch, 40, policy.cfg.optim)
    assert infos[-1]["loss"] < 0.5 * infos[0]["loss"], (infos[0]["loss"], infos[-1]["loss"])


@pytest.mark.parametrize("head", ["gcbc", "dp"])
def test_act_returns_actions_in_the_data_range(head):
    policy, batch = fitted_policy(head)
    train(policy, batch, 5, policy.cfg.optim)
    action = policy.eval().act(batch["obs_rgb"], batch["goal_rgb"], batch["end_effector"],
                               generator=torch.Generator().manual_seed(0))
    assert action.shape == (6, 6) and torch.isfinite(action).all()
    positions = [0, 1, 3, 4]
    low, high = batch["action"][:, positions].min(0).values, batch["action"][:, positions].max(0).values
    assert (action[:, positions] >= low - 1e-6).all() and (action[:, positions] <= high + 1e-6).all()
    assert (action[:, [2, 5]].abs() <= math.pi + 1e-6).all()


def moved_squares(n: int, size: int = 32, side: int = 3, seed: int = 0):
    """n (x_prev, x_cur, action) where a small square moves from one random place to another on a
    textured background (both views show it); the action is pick = its old centre, place = its new
    one, mapped linearly from pixels to a 0.4 m x 0.5 m workspace, yaw 0."""
    g = torch.Generator().manual_seed(seed)
    background = torch.randint(60, 120, (n, 2, 3, size, size), dtype=torch.uint8, generator=g)
    prev, cur = background.clone(), background.clone()
    corners = torch.randint(0, size - side, (n, 2, 2), generator=g)  # (sample, old/new, row/col)
    for i in range(n):
        for image, (r, c) in ((prev, corners[i, 0]), (cur, corners[i, 1])):
            image[i, :, :, r:r + side, c:c + side] = torch.tensor([230, 200, 30], dtype=torch.uint8)[:, None, None]
    centre = (corners.float() + (side - 1) / 2) / (size - 1)  # in [0, 1]
    x, y = 0.3 + 0.4 * centre[..., 0], -0.25 + 0.5 * centre[..., 1]
    action = torch.stack([x[:, 0], y[:, 0], torch.zeros(n), x[:, 1], y[:, 1], torch.zeros(n)], dim=1)
    return prev, cur, action


def test_conv_keypoint_head_learns_where_to_pick_and_place():
    """The CPU presets' encoder localises the change: on held-out squares, the pick and place
    positions it regresses are far closer than the mean action's."""
    torch.manual_seed(0)
    policy = LowLevelPolicy(LowLevelConfig.from_preset("cpu-tiny", encoder="conv-keypoints"))
    prev, cur, action = moved_squares(256)
    policy.normalizer.fit(action)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(1)
    for _ in range(120):
        idx = torch.randint(0, 256, (16,), generator=g)
        loss, _ = policy(prev[idx], cur[idx], torch.zeros(16, dtype=torch.long), action[idx])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    test_prev, test_cur, truth = moved_squares(64, seed=2)
    got = policy.eval().act(test_prev, test_cur, torch.zeros(64, dtype=torch.long))
    for dims in ([0, 1], [3, 4]):  # pick, place
        error = (got[:, dims] - truth[:, dims]).norm(dim=1).mean()
        mean_error = (action[:, dims].mean(0) - truth[:, dims]).norm(dim=1).mean()
        assert error < 0.5 * mean_error, (dims, error.item(), mean_error.item())


def test_low_level_end_effector_changes_the_action():
    policy, batch = fitted_policy("gcbc")
    policy.eval()
    obs, goal = batch["obs_rgb"][:1], batch["goal_rgb"][:1]
    assert not torch.equal(policy.act(obs, goal, torch.tensor([0])), policy.act(obs, goal, torch.tensor([1])))
    with pytest.raises(ValueError, match="end_effector"):
        policy.act(obs, goal, torch.tensor([2]))


# ------------------------------------------------------------------------------------- EMA


def test_ema_warms_up_and_tracks_the_weights():
    cfg = PlannerConfig.from_preset("cpu-tiny", grounding_maps=False)
    planner = VisualPlanner(cfg)
    ema = make_ema(planner, decay=cfg.optim.ema_decay)
    ema.update_parameters(planner)  # the first update copies
    weight = planner.cond_proj.weight
    assert torch.equal(ema.module.cond_proj.weight, weight)
    start = weight.detach().clone()
    with torch.no_grad():
        weight.add_(1.0)
    ema.update_parameters(planner)  # decay min(0.999, 1/10): moves 90% of the way
    assert torch.allclose(ema.module.cond_proj.weight, start + 0.9, atol=1e-6)
    out = sample(ema.module, random_images(1, 32), *condition(cfg, 1), steps=2,
                 generator=torch.Generator().manual_seed(0))
    assert out.shape == (1, 2, 3, 32, 32)
