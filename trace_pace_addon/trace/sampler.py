"""Guided sampling: every agent x sample of a scene in one batched denoiser call per step.

Modes: "clean" (the reference default: gradient of J on the predicted clean trajectory, taken through
the denoiser with respect to the noisy actions, applied to x0 before the posterior), "noisy" (gradient
at the posterior mean), "filter" (no gradients, only the choice of sample), "none" (sample 0).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import numpy as np
import torch

from ..progress import Progress, ensure
from .dataset import NO_MAP_FILL
from .diffusion import Schedule, classifier_free
from .guidance import Objective, Plans, evaluate, total_loss
from .joint_selection import choose_jointly
from .model import TraceModel

MODES = ("clean", "noisy", "filter", "none")
SELECTIONS = ("scene", "joint")
SCENE_WIDE = ("agent_avoidance", "social_groups")  # losses that couple agents: one sample index per scene


@dataclass
class SamplerOptions:
    samples: int = 20
    steps: int = 100  # denoising steps at sampling (<= K = 100; fewer = strided)
    w: float = 0.0  # classifier-free weight
    mode: str = "clean"
    # clean guidance: differentiate J through the denoiser w.r.t. the noisy actions (the reference), or
    # w.r.t. the predicted clean actions only (CPU-friendly: no backward pass through the network)
    through_denoiser: bool = True
    # with coupled losses: "scene" = one sample index for every agent (the reference); "joint" = start
    # there, then let each agent take its own sample while the scene's total loss falls (joint_selection)
    selection: str = "scene"

    def check(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"guidance mode: expected one of {', '.join(MODES)}, got {self.mode!r}")
        if self.selection not in SELECTIONS:
            raise ValueError(f"sample selection: expected one of {', '.join(SELECTIONS)}, got {self.selection!r}")
        if self.samples < 1:
            raise ValueError(f"samples: must be at least 1, got {self.samples}")


@dataclass
class Context:
    """Planning inputs of N agents, in each agent's own frame (see dataset.Batch)."""
    ego_past: torch.Tensor  # (N, 31, 8)
    neigh_past: torch.Tensor  # (N, M, 31, 8)
    raster: torch.Tensor  # (N, 2, 224, 224)
    speed0: torch.Tensor  # (N,)
    world_from_agent: torch.Tensor  # (N, 3) x, y, heading


@dataclass
class SampleResult:
    positions: np.ndarray  # (N, S, T, 2) world
    headings: np.ndarray  # (N, S, T)
    speeds: np.ndarray  # (N, S, T)
    losses: dict = field(default_factory=dict)  # name -> (N, S) unweighted
    chosen: np.ndarray = None  # (N,) sample index per agent

    def best(self) -> tuple[np.ndarray, np.ndarray]:
        n = np.arange(len(self.chosen))
        return self.positions[n, self.chosen], self.headings[n, self.chosen]


def to_world(states: torch.Tensor, world_from_agent: torch.Tensor, n: int, s: int, dt: float) -> Plans:
    """Agent-frame 6-D states (N*S, T, 6) -> world-frame Plans (N, S, T)."""
    w = world_from_agent.to(states.dtype)
    ox, oy, h = w[:, 0, None, None], w[:, 1, None, None], w[:, 2, None, None]
    x, y = states[..., 0].view(n, s, -1), states[..., 1].view(n, s, -1)
    c, si = torch.cos(h), torch.sin(h)
    pos = torch.stack([ox + c * x - si * y, oy + si * x + c * y], -1)
    return Plans(positions=pos, headings=states[..., 3].view(n, s, -1) + h, speeds=states[..., 2].view(n, s, -1),
                 start=w[:, :2], dt=dt)


@torch.no_grad()
def _unconditional(model: TraceModel, ctx: Context):
    """Context with the map and the neighbours dropped, as in training's conditioning dropout."""
    return model.context(ctx.ego_past, torch.zeros_like(ctx.neigh_past), torch.full_like(ctx.raster, NO_MAP_FILL))


def sample(model: TraceModel, schedule: Schedule, ctx: Context, objectives: Sequence[Objective],
           options: SamplerOptions, seed: int = 0, progress: Optional[Progress] = None,
           finalise: Optional[Callable[[Plans], Plans]] = None) -> SampleResult:
    """`finalise` edits the denoised plans before they are scored and chosen (the planner's stops at
    final waypoints), so the choice sees the motion that will be executed."""
    options.check()
    progress = ensure(progress)
    model.eval()
    n, s, horizon, dt = len(ctx.speed0), options.samples, model.cfg.horizon, model.cfg.dt
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        cond, feats = model.context(ctx.ego_past, ctx.neigh_past, ctx.raster)
        uncond = _unconditional(model, ctx) if options.w != 0 else None

    def rep(x):
        return x.repeat_interleave(s, 0)

    cond, feats, speed0 = rep(cond), rep(feats), rep(ctx.speed0)
    if uncond is not None:
        uncond = (rep(uncond[0]), rep(uncond[1]))
    guide = options.mode in ("clean", "noisy") and len(objectives) > 0

    def predict(x_t, i):
        t = int(schedule.timesteps[i])
        tt = torch.full((n * s,), t, dtype=torch.long)
        x0 = model(x_t, tt, speed0, cond, feats)
        if uncond is not None:
            x0 = classifier_free(schedule, x_t, x0, model(x_t, tt, speed0, *uncond), t, options.w)
        return x0

    def plans(actions):
        return to_world(model.states(actions, speed0), ctx.world_from_agent, n, s, dt)

    x = torch.randn(n * s, horizon, 2, generator=gen)
    total = len(schedule.timesteps)
    for k, i in enumerate(reversed(range(total))):
        if guide and options.mode == "clean" and i > 0 and options.through_denoiser:
            x_in = x.detach().requires_grad_(True)
            x0 = predict(x_in, i)
            x0 = x0.detach() - _gradient(total_loss(objectives, plans(x0)), x_in)
        elif guide and options.mode == "clean" and i > 0:
            with torch.no_grad():
                x0 = predict(x, i)
            x0_in = x0.requires_grad_(True)
            x0 = x0.detach() - _gradient(total_loss(objectives, plans(x0_in)), x0_in)
        else:
            with torch.no_grad():
                x0 = predict(x, i)
        mean, std = schedule.posterior(x0.detach(), x, i)
        if guide and options.mode == "noisy" and i > 0:
            m = mean.detach().requires_grad_(True)
            mean = mean - _gradient(total_loss(objectives, plans(m)), m)
        x = (mean + std * torch.randn(x.shape, generator=gen)).detach() if i > 0 else mean.detach()
        progress.report((k + 1) / total, f"denoising step {k + 1}/{total}")

    with torch.no_grad():
        final = plans(x)
        if finalise is not None:
            final = finalise(final)
        losses = {k: v.detach() for k, v in evaluate(objectives, final).items()}
    scored = [o for o in objectives if o.select]
    scored_losses = {o.name: losses[o.name] for o in scored}
    chosen = choose(scored_losses, n, s, options.mode != "none")
    coupled = [name for name in SCENE_WIDE if name in scored_losses]
    if options.selection == "joint" and options.mode != "none" and coupled:
        chosen = choose_jointly(scored, final, scored_losses, coupled, chosen)
    return SampleResult(positions=final.positions.numpy(), headings=final.headings.numpy(),
                        speeds=final.speeds.numpy(), losses={k: v.numpy() for k, v in losses.items()},
                        chosen=chosen)


def _gradient(loss, wrt: torch.Tensor) -> torch.Tensor:
    """dJ/d(wrt); zero when no objective is active (e.g. no footprint touches an obstacle)."""
    if not isinstance(loss, torch.Tensor) or not loss.requires_grad:
        return torch.zeros_like(wrt)
    return torch.autograd.grad(loss, wrt)[0]


def choose(losses: dict[str, torch.Tensor], n: int, s: int, filtering: bool) -> np.ndarray:
    """Per agent the sample with the lowest summed loss, or one index for the whole scene when a loss
    couples agents; sample 0 without filtering or without losses."""
    if not filtering or not losses:
        return np.zeros(n, dtype=np.int64)
    total = sum(losses.values())  # (N, S)
    if any(name in losses for name in SCENE_WIDE):
        return np.full(n, int(total.sum(0).argmin()), dtype=np.int64)
    return total.argmin(1).numpy().astype(np.int64)
