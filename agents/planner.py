"""Visual planner E_phi of CoTDiffusion (reference: Algorithm 1, "Training Fine-grained Diffusion
Model"; §E.1): a classifier-free-guidance diffusion model in pixel space, trained from scratch,
that draws the next subgoal image x_i from the current one x_{i-1}.

    L_phi = || x_i - E_phi(x_{i-1}, z_align^i, P) ||   (forward generation)
          + || x_{i-1} - E_phi(x_i, z_align^i, P) ||   (backward generation)

Each term is the denoising loss of a conditional DDPM, on the noise epsilon by default
(`prediction_type`; "v_prediction" and "sample" (x_0) are offered because at CPU scale they
learn far faster: docs/results.md#the-cpu-presets-departures-from-the-paper):

- the conditioning image enters by channel concatenation: the UNet input is [x_t, x_cond];
- the two views are stacked as channels (V views x 3 colours): one UNet pass draws both views,
  convolutions see both at every pixel (so the views are drawn consistently), and attention
  stays at the resolution of one view (tiling them side by side would double its tokens);
- P (prompt tokens) and z_align reach every cross-attention layer as `encoder_hidden_states`
  = concat(prompt tokens, z_align), with a key padding mask (`planner_condition` builds it);
- the direction (0 forward, 1 backward) is a learned class embedding added to the time
  embedding (`num_class_embeds=2`); it is part of the task, so CFG never drops it;
- with probability `p_uncond` the cross-attention condition is replaced by a learned null token
  (classifier-free guidance, Ho & Salimans 2022); the image condition is never dropped.

With `target="residual"` (the CPU presets) what is diffused is the change r = (x_i - x_{i-1}) / 2
(in [-1, 1] like an image) and the subgoal is x_{i-1} + 2 r: the unchanged background is then
r = 0 rather than a pixel-exact copy of the condition that the UNet has to learn (measured:
docs/results.md#the-cpu-presets-departures-from-the-paper).

Sampling lives in `agents.samplers`. Images go in and come out as uint8 (B, V, 3, H, W).

The configs (`PlannerConfig`, `OptimConfig`, `PRESETS`) live in `agents.config` and are
re-exported here; this module also holds the checkpoint and optimiser helpers that
`agents.low_level` shares.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
import torch.nn.functional as F
from diffusers import DDPMScheduler, UNet2DConditionModel
from diffusers.optimization import get_scheduler
from safetensors.torch import load_file, save_file
from torch import nn

from agents.config import PRESETS, ConfigBase, OptimConfig, PlannerConfig
from agents.drafts import DRAFT_CHANNELS
from cotd_maniskill.residual import RESIDUAL_THRESHOLD, rgb_changed

# ----------------------------------------------------------------------------------- configs
# The configs live in `agents.config`; these names are kept here for the modules that import them.
Config = ConfigBase


# ------------------------------------------------------------------------------ shared helpers


def make_optimizer(model: nn.Module, cfg: OptimConfig) -> torch.optim.AdamW:
    """AdamW; weight decay on matrices and kernels only, not on biases, norms or 1-d embeddings."""
    params = [p for p in model.parameters() if p.requires_grad]
    decay = [p for p in params if p.ndim >= 2]
    no_decay = [p for p in params if p.ndim < 2]
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=tuple(cfg.betas))


def make_lr_scheduler(optimizer: torch.optim.Optimizer, cfg: OptimConfig) -> torch.optim.lr_scheduler.LambdaLR:
    """The learning-rate schedule (linear warm-up, then `cfg.lr_schedule`); step it once per step."""
    return get_scheduler(cfg.lr_schedule, optimizer, num_warmup_steps=cfg.warmup_steps,
                         num_training_steps=cfg.total_steps)


# Levels of 0..255 per unit of the model range [-1, 1] (`images_to_model`): the changed-pixel rule
# (`cotd_maniskill.residual`) counts in levels.
MODEL_LEVELS_PER_UNIT = 127.5

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"


def save_checkpoint(model: nn.Module, path: str | Path) -> Path:
    """Write `model.cfg` as config.json and the state dict as model.safetensors into `path`."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    (path / CONFIG_NAME).write_text(json.dumps(model.cfg.to_dict(), indent=2))
    save_file({k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}, str(path / WEIGHTS_NAME))
    return path


def load_checkpoint(model_cls, config_cls, path: str | Path, device: str | torch.device = "cpu"):
    """Rebuild `model_cls(config_cls.from_dict(config.json))` and load its weights strictly."""
    path = Path(path)
    cfg = config_cls.from_dict(json.loads((path / CONFIG_NAME).read_text()))
    model = model_cls(cfg)
    model.load_state_dict(load_file(str(path / WEIGHTS_NAME), device=str(device)))
    return model.to(device)


def images_to_model(images: torch.Tensor) -> torch.Tensor:
    """uint8 (B, V, 3, H, W) -> float (B, V*3, H, W) in [-1, 1], the views stacked as channels."""
    if images.dtype != torch.uint8 or images.ndim != 5 or images.shape[2] != 3:
        raise ValueError(f"expected uint8 images (B, V, 3, H, W), got {images.dtype} {tuple(images.shape)}")
    b, v, c, h, w = images.shape
    return images.reshape(b, v * c, h, w).float() / 127.5 - 1.0


def model_to_images(x: torch.Tensor, views: int) -> torch.Tensor:
    """float (B, V*3, H, W) in [-1, 1] -> uint8 (B, V, 3, H, W)."""
    b, _, h, w = x.shape
    return ((x.clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8).reshape(b, views, 3, h, w)


# ------------------------------------------------------------------------------------ planner


def planner_condition(prompt_tokens: torch.Tensor, prompt_mask: torch.Tensor, z_align: torch.Tensor):
    """The cross-attention condition: concat(prompt tokens (B, L, D), z_align (B, D) or (B, 1, D))
    -> tokens (B, L+1, D) and key mask (B, L+1) bool (True = attend)."""
    if z_align.ndim == 2:
        z_align = z_align[:, None]
    tokens = torch.cat([prompt_tokens, z_align.to(prompt_tokens.dtype)], dim=1)
    mask = torch.cat([prompt_mask.bool(), torch.ones(z_align.shape[:2], dtype=torch.bool, device=z_align.device)], 1)
    return tokens, mask


def forward_backward_batch(x_prev, x_cur, cond_tokens, cond_mask, spatial: torch.Tensor | None = None,
                           spatial_backward: torch.Tensor | None = None) -> dict:
    """Keyword arguments of `VisualPlanner.forward` for both generation directions of a batch of
    pairs (x_{i-1}, x_i): forward x_{i-1} -> x_i (direction 0) and backward x_i -> x_{i-1}
    (direction 1), both conditioned on the same z_align^i and P. `spatial`: the forward
    direction's grounding maps (B, 2, H, W) = (source, destination); backward, the two swap
    (what moves from x_i back to x_{i-1} is where the forward step put it), unless
    `spatial_backward` gives the backward direction's own (with a draft, which is drawn from x_i)."""
    b = x_prev.shape[0]
    direction = torch.cat([torch.zeros(b, dtype=torch.long), torch.ones(b, dtype=torch.long)]).to(x_prev.device)
    out = dict(x_cond=torch.cat([x_prev, x_cur]), x_target=torch.cat([x_cur, x_prev]),
               cond_tokens=torch.cat([cond_tokens, cond_tokens]), cond_mask=torch.cat([cond_mask, cond_mask]),
               direction=direction)
    if spatial is not None:
        out["spatial"] = torch.cat([spatial, spatial.flip(1) if spatial_backward is None else spatial_backward])
    return out


#: Input channels of the grounding maps (`agents.grounding.planner_maps`: source, destination).
SPATIAL_CHANNELS = 2


def spatial_channels(cfg: PlannerConfig) -> int:
    """The planner's spatial input channels: the grounding maps, and the drafted change of the
    top view after them with `grounded_draft` (`agents.drafts.draft_channels`)."""
    if not cfg.grounding_maps:
        return 0
    return SPATIAL_CHANNELS + (DRAFT_CHANNELS if cfg.grounded_draft else 0)


class VisualPlanner(nn.Module):
    """E_phi(x_cond, z_align, P): predicts the noise of the noised target image (or v or x_0, as
    `cfg.prediction_type` says); see the module doc."""

    FORWARD, BACKWARD = 0, 1

    def __init__(self, cfg: PlannerConfig):
        super().__init__()
        self.cfg = cfg
        channels = 3 * cfg.num_views
        self.unet = UNet2DConditionModel(
            sample_size=cfg.image_size,
            in_channels=2 * channels + spatial_channels(cfg),
            out_channels=channels,
            down_block_types=tuple("CrossAttnDownBlock2D" if a else "DownBlock2D" for a in cfg.attention_levels),
            up_block_types=tuple("CrossAttnUpBlock2D" if a else "UpBlock2D" for a in reversed(cfg.attention_levels)),
            mid_block_type="UNetMidBlock2DCrossAttn",
            block_out_channels=tuple(cfg.block_out_channels),
            layers_per_block=cfg.layers_per_block,
            cross_attention_dim=cfg.cross_attention_dim,
            # diffusers reads `attention_head_dim` as the number of heads (its `num_attention_heads`
            # argument is refused for this model); see UNet2DConditionModel.__init__.
            attention_head_dim=cfg.attention_heads,
            norm_num_groups=cfg.norm_num_groups,
            num_class_embeds=2,
        )
        if cfg.zero_init_output:
            nn.init.zeros_(self.unet.conv_out.weight)
            nn.init.zeros_(self.unet.conv_out.bias)
        self.cond_proj = nn.Linear(cfg.embed_dim, cfg.cross_attention_dim)
        self.training_progress = 0.0  # step / total_steps of the planner stage (`change_weight_now`)
        self.null_token = nn.Parameter(torch.randn(cfg.cross_attention_dim) * 0.02)
        self.noise_scheduler = DDPMScheduler(num_train_timesteps=cfg.num_train_timesteps,
                                             beta_schedule=cfg.beta_schedule,
                                             prediction_type=cfg.prediction_type)

    def encode_condition(self, cond_tokens: torch.Tensor, cond_mask: torch.Tensor,
                         drop: torch.Tensor | None = None):
        """Project the condition to the cross-attention width. Rows where `drop` is True become
        the unconditional condition: the learned null token, the other positions masked out."""
        if cond_tokens.ndim != 3 or cond_tokens.shape[-1] != self.cfg.embed_dim:
            raise ValueError(f"cond_tokens must be (B, L, {self.cfg.embed_dim}), got {tuple(cond_tokens.shape)}")
        if cond_mask.shape != cond_tokens.shape[:2] or cond_mask.dtype != torch.bool:
            raise ValueError(f"cond_mask must be bool {tuple(cond_tokens.shape[:2])}, got {cond_mask.dtype} "
                             f"{tuple(cond_mask.shape)}")
        if not bool(cond_mask.any(dim=1).all()):
            raise ValueError("cond_mask leaves a sample with no token to attend to")
        hidden = self.cond_proj(cond_tokens)
        if drop is None:
            return hidden, cond_mask
        null_mask = torch.zeros_like(cond_mask)
        null_mask[:, 0] = True
        hidden = torch.where(drop[:, None, None], self.null_token.to(hidden.dtype).expand_as(hidden), hidden)
        return hidden, torch.where(drop[:, None], null_mask, cond_mask)

    def to_target(self, x_target: torch.Tensor, x_cond: torch.Tensor) -> torch.Tensor:
        """What is diffused for the target image (model range, `images_to_model`): the image, or
        with `target="residual"` the change (x_target - x_cond) / 2."""
        return x_target if self.cfg.target == "image" else (x_target - x_cond) / 2

    def from_target(self, x: torch.Tensor, x_cond: torch.Tensor) -> torch.Tensor:
        """The image (model range) from a sampled target: the inverse of `to_target`."""
        return x if self.cfg.target == "image" else (x_cond + 2 * x).clamp(-1, 1)

    def change_weight_now(self) -> float:
        """w at `training_progress` (0 at the planner's first step, 1 at its last; the trainer sets
        it): `change_weight`, falling geometrically to `change_weight_end` when that is set."""
        w0, w1 = self.cfg.change_weight, self.cfg.change_weight_end
        if w1 is None:
            return w0
        return w0 * (w1 / w0) ** min(max(self.training_progress, 0.0), 1.0)

    def change_weights(self, x_target: torch.Tensor, x_cond: torch.Tensor) -> torch.Tensor | None:
        """Per-pixel loss weights (B, 3V, H, W): 1 + w (`change_weight_now`) where the target differs
        from the condition (any colour of that view by more than `RESIDUAL_THRESHOLD` levels, the
        dataset's residual rule), 1 elsewhere; None when `change_weight` is 0 (the paper's plain mean)."""
        weight = self.change_weight_now()
        if weight == 0:
            return None
        b, c, h, w = x_target.shape
        views = (b, self.cfg.num_views, 3, h, w)
        changed = rgb_changed(x_target.view(views), x_cond.view(views), RESIDUAL_THRESHOLD, MODEL_LEVELS_PER_UNIT)
        weights = 1 + weight * changed.to(x_target.dtype)[:, :, None]
        return weights.expand(views).reshape(b, c, h, w)

    def predict(self, x_t: torch.Tensor, t: torch.Tensor, x_cond: torch.Tensor, hidden: torch.Tensor,
                mask: torch.Tensor, direction: torch.Tensor, spatial: torch.Tensor | None = None) -> torch.Tensor:
        """The UNet's output (epsilon by default) for x_t at step t given x_cond, the encoded
        condition (`encode_condition`), the direction and, with `grounding_maps`, the grounding
        maps `spatial` (B, 2, H, W); images as `images_to_model` gives them."""
        inputs = [x_t, x_cond]
        if self.cfg.grounding_maps:
            expected = (x_t.shape[0], spatial_channels(self.cfg), *x_t.shape[-2:])
            if spatial is None or spatial.shape != expected:
                what = "the grounding maps and the draft" if self.cfg.grounded_draft else "the grounding maps"
                raise ValueError(f"planner.grounding_maps: needs {what} {expected}, got "
                                 f"{None if spatial is None else tuple(spatial.shape)}")
            inputs.append(spatial.to(x_t.dtype))
        elif spatial is not None:
            raise ValueError("grounding maps given to a planner made without planner.grounding_maps")
        return self.unet(torch.cat(inputs, dim=1), t, encoder_hidden_states=hidden,
                         encoder_attention_mask=mask, class_labels=direction).sample

    def forward(self, x_cond: torch.Tensor, x_target: torch.Tensor, cond_tokens: torch.Tensor,
                cond_mask: torch.Tensor, direction: torch.Tensor, generator: torch.Generator | None = None,
                spatial: torch.Tensor | None = None):
        """L_phi on a batch: the denoising MSE (on epsilon by default), averaged within each direction
        present and summed over directions (the reference's forward + backward generation terms).
        The condition is dropped with probability `p_uncond` in training mode only. Returns
        (loss, info); with `prediction_type="sample"` info["loss_copy"] is the same loss for the
        prediction "x_i = x_{i-1}", the level of a planner that has learned nothing."""
        x0 = images_to_model(x_target)
        xc = images_to_model(x_cond)
        if xc.shape != x0.shape or x0.shape[1] != 3 * self.cfg.num_views or x0.shape[-1] != self.cfg.image_size:
            raise ValueError(f"x_cond and x_target must both be (B, {self.cfg.num_views}, 3, {self.cfg.image_size}, "
                             f"{self.cfg.image_size}), got {tuple(x_cond.shape)} and {tuple(x_target.shape)}")
        direction = direction.long()
        if direction.shape != (x0.shape[0],) or not bool(((direction == 0) | (direction == 1)).all()):
            raise ValueError(f"direction must be (B,) of 0 (forward) / 1 (backward), got {direction}")
        weights = self.change_weights(x0, xc)
        x0 = self.to_target(x0, xc)
        b, device = x0.shape[0], x0.device
        noise = torch.randn(x0.shape, generator=generator, device=device)
        t = torch.randint(0, self.cfg.num_train_timesteps, (b,), generator=generator, device=device)
        p_drop = self.cfg.p_uncond if self.training else 0.0
        drop = torch.rand(b, generator=generator, device=device) < p_drop
        x_t = self.noise_scheduler.add_noise(x0, noise, t)
        hidden, mask = self.encode_condition(cond_tokens, cond_mask, drop)
        prediction = self.predict(x_t, t, xc, hidden, mask, direction, spatial)
        if self.cfg.prediction_type == "epsilon":
            target = noise
        elif self.cfg.prediction_type == "v_prediction":
            target = self.noise_scheduler.get_velocity(x0, noise, t)
        else:
            target = x0

        def per_sample(pred: torch.Tensor) -> torch.Tensor:
            squared = F.mse_loss(pred, target, reduction="none")
            if weights is None:
                return squared.mean(dim=(1, 2, 3))
            return (weights * squared).sum(dim=(1, 2, 3)) / weights.sum(dim=(1, 2, 3))

        def per_direction(values: torch.Tensor) -> dict[str, torch.Tensor]:
            return {name: values[direction == d].mean()
                    for d, name in ((self.FORWARD, "loss_forward"), (self.BACKWARD, "loss_backward"))
                    if (direction == d).any()}

        terms = per_direction(per_sample(prediction))
        loss = sum(terms.values())
        info = {"p_dropped": drop.float().mean().item(), "change_weight": self.change_weight_now(),
                **{name: term.item() for name, term in terms.items()}}
        if self.cfg.prediction_type == "sample":
            # The same loss for the prediction x_i = x_{i-1}: a planner that has learned nothing
            # but the copy sits at this level, whatever the weighting.
            with torch.no_grad():
                info["loss_copy"] = sum(per_direction(per_sample(self.to_target(xc, xc))).values()).item()
        info["loss"] = loss.item()
        return loss, info

    def save_pretrained(self, path: str | Path) -> Path:
        return save_checkpoint(self, path)

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str | torch.device = "cpu") -> "VisualPlanner":
        return load_checkpoint(cls, PlannerConfig, path, device)


__all__ = ["Config", "OptimConfig", "PlannerConfig", "PRESETS", "VisualPlanner", "planner_condition",
           "forward_backward_batch", "make_optimizer", "make_lr_scheduler", "save_checkpoint", "load_checkpoint",
           "images_to_model", "model_to_images", "spatial_channels"]
