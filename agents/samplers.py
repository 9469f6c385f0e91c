"""Samplers of the visual planner, apart from the model (as diffusers keeps model and scheduler).

`sample` draws a subgoal image with classifier-free guidance (§E.1: omega = 2.0):

    eps = eps_uncond + omega * (eps_cond - eps_uncond)

by DDIM (the paper: 50 steps, eta = 0) or DPM-Solver++ (2nd order multistep; the reference's
"future work" for faster sampling) with any step count. The denoising loop is written out below.

Measured on an undertrained epsilon model (a one-pair overfit), DPM-Solver++ does much worse
than DDIM: it rebuilds the noise from the clipped x_0, where DDIM keeps the model's noise
(DDIM with `use_clipped_model_output` is as bad). With v-prediction the two are alike.
"""

from __future__ import annotations

import torch
from diffusers import DDIMScheduler, DPMSolverMultistepScheduler

from agents.planner import PlannerConfig, VisualPlanner, images_to_model, model_to_images

SAMPLERS = ("ddim", "dpm++")
DEFAULT_STEPS = {"ddim": 50, "dpm++": 20}


def make_scheduler(cfg: PlannerConfig, sampler: str):
    """A fresh (stateful) inference scheduler on the planner's training noise schedule. Both clip
    the predicted x_0 to the image range [-1, 1], as suits pixel-space diffusion."""
    common = dict(num_train_timesteps=cfg.num_train_timesteps, beta_schedule=cfg.beta_schedule,
                  prediction_type=cfg.prediction_type)
    if sampler == "ddim":
        # "trailing" starts at t = T-1, the noise level x_T is drawn at (Lin et al., WACV 2024, "Common
        # diffusion noise schedules and sample steps are flawed"); it also measured better here.
        return DDIMScheduler(**common, clip_sample=True, clip_sample_range=1.0, timestep_spacing="trailing")
    if sampler == "dpm++":
        # DPM-Solver has no plain clipping; thresholding at ratio 1.0 with max value 1.0 is exactly
        # clamping x_0 to [-1, 1].
        return DPMSolverMultistepScheduler(**common, algorithm_type="dpmsolver++", solver_order=2,
                                           thresholding=True, dynamic_thresholding_ratio=1.0,
                                           sample_max_value=1.0)
    raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")


@torch.no_grad()
def sample(planner: VisualPlanner, x_cond: torch.Tensor, cond_tokens: torch.Tensor, cond_mask: torch.Tensor,
           sampler: str = "ddim", steps: int | None = None, guidance_scale: float | None = None,
           generator: torch.Generator | None = None, direction: int = VisualPlanner.FORWARD) -> torch.Tensor:
    """Draw x_target ~ E_phi(x_cond, condition): uint8 (B, V, 3, H, W) from uint8 x_cond of the same
    shape. `steps` defaults to `DEFAULT_STEPS[sampler]`, `guidance_scale` to the planner config's
    (2.0). With guidance 1 only the conditional model runs. A residual-target planner samples the
    change and returns x_cond plus it. Use the EMA copy of the planner at
    test time. The result depends only on the inputs and `generator`'s state."""
    cfg = planner.cfg
    scheduler = make_scheduler(cfg, sampler)
    steps = DEFAULT_STEPS[sampler] if steps is None else steps
    scale = cfg.guidance_scale if guidance_scale is None else float(guidance_scale)
    if not (isinstance(steps, int) and steps > 0):
        raise ValueError(f"steps must be a positive int, got {steps!r}")
    if scale < 1:
        raise ValueError(f"guidance_scale must be >= 1, got {scale}")
    scheduler.set_timesteps(steps)

    device = next(planner.parameters()).device
    xc = images_to_model(x_cond).to(device)
    b = xc.shape[0]
    directions = torch.full((b,), direction, dtype=torch.long, device=device)
    hidden, mask = planner.encode_condition(cond_tokens.to(device), cond_mask.to(device))
    if scale != 1.0:
        # One UNet pass evaluates both branches: rows [:b] conditional, rows [b:] unconditional.
        hidden_u, mask_u = planner.encode_condition(cond_tokens.to(device), cond_mask.to(device),
                                                    drop=torch.ones(b, dtype=torch.bool, device=device))
        hidden, mask = torch.cat([hidden, hidden_u]), torch.cat([mask, mask_u])
        xc, directions = torch.cat([xc, xc]), torch.cat([directions, directions])

    x = torch.randn((b, *xc.shape[1:]), generator=generator, device=device) * scheduler.init_noise_sigma
    # eps is v or x_0 under those prediction types; guidance is linear, so it applies alike.
    for t in scheduler.timesteps:
        x_in = scheduler.scale_model_input(x, t)
        if scale == 1.0:
            eps = planner.predict(x_in, t, xc, hidden, mask, directions)
        else:
            eps_cond, eps_uncond = planner.predict(torch.cat([x_in, x_in]), t, xc, hidden, mask, directions).chunk(2)
            eps = eps_uncond + scale * (eps_cond - eps_uncond)
        x = scheduler.step(eps, t, x, generator=generator).prev_sample
    return model_to_images(planner.from_target(x, xc[:b]), cfg.num_views)


__all__ = ["SAMPLERS", "DEFAULT_STEPS", "make_scheduler", "sample"]
