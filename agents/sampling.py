"""The visual planner's sampling loop, apart from the model (as diffusers keeps model and scheduler).

`sample` draws a subgoal image with classifier-free guidance (§E.1: omega = 2.0):

    eps = eps_uncond + omega * (eps_cond - eps_uncond)

stepped by one of the registered samplers (`agents.samplers`: DDIM, DPM-Solver++) with any step
count. The denoising loop is written out below.
"""

from __future__ import annotations

from typing import Any, Mapping

import torch

from agents.planner import VisualPlanner, images_to_model, model_to_images
from agents.samplers import get_sampler, make_scheduler


@torch.no_grad()
def sample(planner: VisualPlanner, x_cond: torch.Tensor, cond_tokens: torch.Tensor, cond_mask: torch.Tensor,
           sampler: str = "ddim", steps: int | None = None, guidance_scale: float | None = None,
           generator: torch.Generator | None = None, direction: int = VisualPlanner.FORWARD,
           scheduler_config: Mapping[str, Any] | None = None, spatial: torch.Tensor | None = None) -> torch.Tensor:
    """Draw x_target ~ E_phi(x_cond, condition): uint8 (B, V, 3, H, W) from uint8 x_cond of the same
    shape. `steps` defaults to the sampler's `default_steps`, `guidance_scale` to the planner
    config's (2.0). `scheduler_config`: the sampler's saved scheduler config (a checkpoint's,
    `CoTDiffusionPolicy.scheduler_config`); None builds it from the settings in `agents.samplers`.
    With guidance 1 only the conditional model runs. A residual-target planner samples the
    change and returns x_cond plus it. `spatial`: the grounding maps (B, 2, H, W) of a planner
    made with `grounding_maps` (kept in both guidance branches, like the image condition). Use
    the EMA copy of the planner at test time. The result
    depends only on the inputs and `generator`'s state."""
    cfg = planner.cfg
    scheduler = make_scheduler(cfg, sampler, scheduler_config)
    steps = get_sampler(sampler).default_steps if steps is None else steps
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
    spatial = None if spatial is None else spatial.to(device)
    hidden, mask = planner.encode_condition(cond_tokens.to(device), cond_mask.to(device))
    if scale != 1.0:
        # One UNet pass evaluates both branches: rows [:b] conditional, rows [b:] unconditional.
        hidden_u, mask_u = planner.encode_condition(cond_tokens.to(device), cond_mask.to(device),
                                                    drop=torch.ones(b, dtype=torch.bool, device=device))
        hidden, mask = torch.cat([hidden, hidden_u]), torch.cat([mask, mask_u])
        xc, directions = torch.cat([xc, xc]), torch.cat([directions, directions])
        spatial = None if spatial is None else torch.cat([spatial, spatial])

    x = torch.randn((b, *xc.shape[1:]), generator=generator, device=device) * scheduler.init_noise_sigma
    # eps is v or x_0 under those prediction types; guidance is linear, so it applies alike.
    for t in scheduler.timesteps:
        x_in = scheduler.scale_model_input(x, t)
        if scale == 1.0:
            eps = planner.predict(x_in, t, xc, hidden, mask, directions, spatial)
        else:
            eps_cond, eps_uncond = planner.predict(torch.cat([x_in, x_in]), t, xc, hidden, mask, directions,
                                                   spatial).chunk(2)
            eps = eps_uncond + scale * (eps_cond - eps_uncond)
        x = scheduler.step(eps, t, x, generator=generator).prev_sample
    return model_to_images(planner.from_target(x, xc[:b]), cfg.num_views)


__all__ = ["sample"]
