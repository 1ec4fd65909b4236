"""Guided sampling: every agent x sample of a scene in one batched denoiser pass per step (in fixed blocks
of the batch shared by a thread pool, so a seed gives the same plan on any thread count).

Modes: "clean" (the reference default: gradient of J on the predicted clean trajectory, taken through
the denoiser with respect to the noisy actions, applied to x0 before the posterior), "noisy" (gradient
at the posterior mean), "filter" (no gradients, only the choice of sample), "none" (sample 0).
Solvers (diffusion.Stepper): at the training schedule's K steps the reference's DDPM; below it, by default,
DDIM with eta 0.5 and half the guidance step (FEW_STEPS; measured in docs/results/trace_sampler.md).
A replan may start from the previous plan's samples instead of noise, in fewer steps (WarmStart; off by default).
Agents with a FixedPaths path (the planner's: standing at the end of their route) are not sampled at all.
"""
from __future__ import annotations

import math
import numbers
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Callable, Optional, Sequence, Union

import numpy as np
import torch

from ..errors import PipelineError
from ..progress import Progress, ensure
from ..threads import one_thread
from .dataset import NO_MAP_FILL
from .diffusion import SOLVERS, Schedule, Stepper, classifier_free
from .guidance import Objective, Plans, evaluate, total_loss
from .joint_selection import choose_jointly
from .model import TraceModel

MODES = ("clean", "noisy", "filter", "none")
SELECTIONS = ("scene", "joint")
NOISY_SCALES = ("x0", "variance", "none")
# the sampler below the training schedule's K steps (measured against the 100-step reference on the same
# scenes, docs/results/trace_sampler.md): DDIM with half the DDPM noise, half the guidance step
FEW_STEPS = {"solver": "ddim", "eta": 0.5, "guidance_scale": 0.5}
# the network passes run on blocks of the batch, as many as its size gives (not the thread count: results are
# independent of threads), a power of two up to MAX_BLOCKS (that many threads at most); blocks of ~200 rows
# run ~15 % faster per row than blocks of 100 (docs/results/trace_bench.md)
BLOCK_ROWS, MAX_BLOCKS = 200, 8
SCENE_WIDE = ("agent_avoidance", "social_groups")  # losses that couple agents: one sample index per scene


class OptionError(PipelineError, ValueError):
    """A sampler option with a bad value; the message names the field. The user's mistake, so the command
    line and the worker report it in one line (PipelineError), and a ValueError as before."""


@dataclass
class SamplerOptions:
    samples: int = 20
    steps: int = 100  # denoising steps at sampling (<= K = 100; fewer = strided)
    w: float = 0.0  # classifier-free weight
    mode: str = "clean"
    # clean guidance: differentiate J through the denoiser w.r.t. the noisy actions (the reference), or
    # w.r.t. the predicted clean actions only (CPU-friendly: no backward pass through the network)
    through_denoiser: bool = True
    # replans with the previous plan given (`sample(previous=...)`): run only the last warm_steps of the
    # denoising steps, each sample from its own previous path noised to that step's level (SDEdit), the
    # first plan from noise as before; "auto" = half the steps below the training schedule's K, off at K;
    # 0 / None: off (the default: replans inherit the previous accelerations, and speeds crept up,
    # docs/results/trace_bench.md)
    warm_steps: Union[int, str, None] = None
    # with coupled losses: "scene" = one sample index for every agent (the reference); "joint" = start
    # there, then let each agent take its own sample while the scene's total loss falls (joint_selection)
    selection: str = "scene"
    # the update between denoising steps (diffusion.Stepper): "ddpm" = respaced DDPM ancestral sampling
    # (the reference), "ddim" (stochasticity eta; 1 = ddpm), "dpm2m" = DPM-Solver++(2M) (eta > 0: SDE);
    # "auto": the reference at the training schedule's K steps, FEW_STEPS below it
    solver: str = "auto"
    eta: Optional[float] = None  # None: the solver's default (FEW_STEPS, or 1)
    # clean guidance: the gradient's multiplier per denoising step (1 = the reference's one gradient step;
    # None: FEW_STEPS below K steps, 1 at K)
    guidance_scale: Optional[float] = None
    # noisy guidance: the gradient at the mean times noisy_factor times "x0" = the step's x0 coefficient
    # (how far clean guidance would move the mean), "variance" = the step's variance (classifier
    # guidance), "none" = 1. The released code: "none" and factor 1, which overshoots with the
    # clean-guidance weights (spread of the guided samples ~2 m; docs/results/trace_sampler.md)
    noisy_scale: str = "x0"
    noisy_factor: float = 0.1

    def resolved(self, steps: int, train_steps: int) -> "SamplerOptions":
        """These options with "auto" / None replaced by what they mean for `steps` denoising steps of a
        model trained with K = train_steps."""
        fast = FEW_STEPS if steps < train_steps else {"solver": "ddpm", "eta": 1.0, "guidance_scale": 1.0}
        solver = fast["solver"] if self.solver == "auto" else self.solver
        eta = self.eta if self.eta is not None else (fast["eta"] if self.solver == "auto" else 1.0)
        scale = fast["guidance_scale"] if self.guidance_scale is None else self.guidance_scale
        warm = (max(1, steps // 2) if steps < train_steps else None) if self.warm_steps == "auto" else self.warm_steps
        return replace(self, solver=solver, eta=eta, guidance_scale=scale, warm_steps=warm or None)

    def check(self) -> None:
        if self.solver not in SOLVERS + ("auto",):
            raise OptionError(f"solver: expected one of {', '.join(SOLVERS + ('auto',))}, got {self.solver!r}")
        for name in ("eta", "guidance_scale"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, numbers.Real)):
                raise OptionError(f"{name}: expected a number, got {value!r}")
        if self.eta is not None and not 0.0 <= self.eta <= 1.0:
            raise OptionError(f"eta: must be in [0, 1], got {self.eta}")
        if self.guidance_scale is not None and not 0.0 <= self.guidance_scale < float("inf"):
            raise OptionError(f"guidance_scale: must be a finite number >= 0, got {self.guidance_scale}")
        if self.noisy_scale not in NOISY_SCALES:
            raise OptionError(f"noisy_scale: expected one of {', '.join(NOISY_SCALES)}, got {self.noisy_scale!r}")
        if self.mode not in MODES:
            raise OptionError(f"guidance mode: expected one of {', '.join(MODES)}, got {self.mode!r}")
        if self.selection not in SELECTIONS:
            raise OptionError(f"sample selection: expected one of {', '.join(SELECTIONS)}, got {self.selection!r}")
        if self.samples < 1:
            raise OptionError(f"samples: must be at least 1, got {self.samples}")
        if self.warm_steps not in (None, "auto") and (isinstance(self.warm_steps, bool)
                                                      or not isinstance(self.warm_steps, int) or self.warm_steps < 0):
            raise OptionError(f"warm_steps: must be 'auto' or a whole number >= 0 (0: off), got {self.warm_steps!r}")


@dataclass
class Context:
    """Planning inputs of N agents, in each agent's own frame (see dataset.Batch)."""
    ego_past: torch.Tensor  # (N, 31, 8)
    neigh_past: torch.Tensor  # (N, M, 31, 8)
    raster: torch.Tensor  # (N, 2, 224, 224)
    speed0: torch.Tensor  # (N,)
    world_from_agent: torch.Tensor  # (N, 3) x, y, heading


@dataclass
class WarmStart:
    """The previous plan's samples, which a replan may start from (SamplerOptions.warm_steps): every sample
    from its own previous path, so the replan keeps the previous plan's spread of alternatives (starting all
    from the chosen path lost it: the two-way corridor's jams stayed jammed, docs/results/trace_bench.md)."""
    time: float  # when it was planned (s)
    headings: np.ndarray  # (N, S, T) world
    speeds: np.ndarray  # (N, S, T)

    def actions(self, now: float, dt: float, horizon: int) -> torch.Tensor:
        """Metric actions (N, S, horizon, 2) that go on from `now` as these paths did: their accelerations
        and yaw rates from the step they have reached (action j moves state j-1 to state j), then straight
        on at their last speed. Actions are frame-free, so they hold from wherever the agent now is."""
        shift = int(round((now - self.time) / dt))
        rates = np.stack([np.diff(self.speeds, axis=-1), np.diff(np.unwrap(self.headings, axis=-1), axis=-1)], -1) / dt
        rest = rates[..., max(shift - 1, 0):, :][..., :horizon, :]
        out = np.zeros(rates.shape[:-2] + (horizon, 2), dtype=np.float32)
        out[..., :rest.shape[-2], :] = rest
        return torch.from_numpy(out)


@dataclass
class FixedPaths:
    """Agents that are not sampled: each keeps one given path in every sample (the planner's agents standing
    at the end of their route, whose every sample its stop edit replaces anyway). The guidance, `finalise`
    and the choice see them on that path; the network runs only for the others."""
    agents: np.ndarray  # (N,) bool
    positions: np.ndarray  # (K, T, 2) world, K = agents.sum()
    headings: np.ndarray  # (K, T)
    speeds: np.ndarray  # (K, T)

    def insert(self, sampled: Plans, start: torch.Tensor) -> Plans:
        """The N agents' plans: the sampled agents' rows (N - K, S, T) with the fixed paths in every sample."""
        s = sampled.positions.shape[1]
        order = torch.from_numpy(np.argsort(np.argsort(self.agents, kind="stable"), kind="stable"))
        fixed = lambda a: torch.as_tensor(a, dtype=sampled.positions.dtype)[:, None].expand(-1, s, *a.shape[1:])
        both = lambda mine, given: torch.cat([mine, fixed(given)])[order]
        return Plans(positions=both(sampled.positions, self.positions), headings=both(sampled.headings, self.headings),
                     speeds=both(sampled.speeds, self.speeds), start=start, dt=sampled.dt)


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
           finalise: Optional[Callable[[Plans], Plans]] = None, workers: Optional[int] = None,
           previous: Optional[WarmStart] = None, now: float = 0.0, fixed: Optional[FixedPaths] = None) -> SampleResult:
    """`finalise` edits the denoised plans before they are scored and chosen (the planner's stops at
    final waypoints), so the choice sees the motion that will be executed. With `options.warm_steps`, a
    replan at time `now` starts from the `previous` plan (WarmStart), in fewer denoising steps. The agents
    of `fixed` are not sampled: they keep its paths.

    The same seed gives the same result on any number of threads: every torch op runs on one thread, and
    the network's passes are split into `blocks(rows)` fixed blocks of the batch that `workers` threads
    (default: torch's thread count) share. With torch's own threading, float sums (GroupNorm's backward at least)
    were split by thread count: 1 and 2 threads gave plans mm apart, which
    the sample choice and replanning amplified to metres (docs/results/trace_sampler.md)."""
    workers = default_workers() if workers is None else workers
    with one_thread(), ThreadPoolExecutor(max(1, min(workers, MAX_BLOCKS))) as pool:
        return _sample(model, schedule, ctx, objectives, options, seed, ensure(progress), finalise, pool,
                       previous, now, fixed)


def default_workers() -> int:
    """Threads for the network passes: torch's thread count, at most the cores this process may run on.
    They are plain threads that each run whole blocks (every op single-threaded), so a busy machine slows
    them in proportion instead of stalling torch's spin-waiting thread team (docs/results/trace_bench.md)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(torch.get_num_threads(), cores, MAX_BLOCKS))


def blocks(rows: int) -> int:
    """How many blocks a batch of `rows` trajectories is split into for the network passes."""
    return min(MAX_BLOCKS, 2 ** max(0, round(math.log2(max(rows, 1) / BLOCK_ROWS))))


def _sample(model, schedule, ctx, objectives, options, seed, progress, finalise, pool, previous, now, fixed) -> SampleResult:
    options.check()
    options = options.resolved(len(schedule.timesteps), schedule.train_steps)
    model.eval()
    s, horizon, dt = options.samples, model.cfg.horizon, model.cfg.dt
    origin = ctx.world_from_agent[:, :2]  # every agent's current position
    if fixed is not None and fixed.agents.any():
        sampled = torch.from_numpy(np.flatnonzero(~fixed.agents))
        ctx = Context(*(t[sampled] for t in (ctx.ego_past, ctx.neigh_past, ctx.raster, ctx.speed0, ctx.world_from_agent)))
        if previous is not None:
            previous = WarmStart(previous.time, previous.headings[sampled.numpy()], previous.speeds[sampled.numpy()])
    else:
        fixed = None
    n = len(ctx.speed0)
    gen = torch.Generator().manual_seed(seed)
    if n == 0:  # everyone keeps a fixed path: nothing to denoise
        none = Plans(positions=torch.zeros(0, s, horizon, 2), headings=torch.zeros(0, s, horizon),
                     speeds=torch.zeros(0, s, horizon), start=origin[:0], dt=dt)
        return _finish(fixed.insert(none, origin), objectives, options, finalise, s)
    with torch.no_grad():
        cond, feats = model.context(ctx.ego_past, ctx.neigh_past, ctx.raster)
        uncond = _unconditional(model, ctx) if options.w != 0 else None

    def rep(x):
        return x.repeat_interleave(s, 0)

    cond, feats, speed0 = rep(cond), rep(feats), rep(ctx.speed0)
    inputs = [speed0, cond, feats] + ([rep(u) for u in uncond] if uncond is not None else [])
    chunks = blocks(n * s)
    input_blocks = [t.tensor_split(chunks) for t in inputs]
    guide = options.mode in ("clean", "noisy") and len(objectives) > 0

    def denoise(x_blocks, i, grad: bool) -> list[torch.Tensor]:
        """x0 of each block of noisy actions, in parallel; with `grad`, each block keeps its graph."""
        t = int(schedule.timesteps[i])

        def block(xb, sb, cb, fb, *uncond_b):
            with torch.set_grad_enabled(grad):  # grad mode is per thread
                tt = torch.full((len(xb),), t, dtype=torch.long)
                x0 = model(xb, tt, sb, cb, fb)
                if uncond_b:
                    x0 = classifier_free(schedule, xb, x0, model(xb, tt, sb, *uncond_b), t, options.w)
                return x0

        return list(pool.map(block, x_blocks, *input_blocks))

    def through_denoiser(x_blocks, x0_blocks, grad_x0) -> torch.Tensor:
        """(d x0 / d x_t)^T grad_x0, block by block in parallel."""
        vjp = lambda xb, yb, gb: torch.autograd.grad(yb, xb, gb)[0]
        return torch.cat(list(pool.map(vjp, x_blocks, x0_blocks, grad_x0.tensor_split(chunks))))

    def plans(actions):
        mine = to_world(model.states(actions, speed0), ctx.world_from_agent, n, s, dt)
        return mine if fixed is None else fixed.insert(mine, origin)

    x = torch.randn(n * s, horizon, 2, generator=gen)
    stepper = Stepper(schedule, options.solver, options.eta)
    total = len(schedule.timesteps)
    if previous is not None and options.warm_steps is not None and options.warm_steps < total \
            and previous.speeds.shape[:2] == (n, s):
        total = options.warm_steps  # x at the kept steps' noise level: q(x_t | previous plan's actions)
        start = model.normaliser.norm_actions(previous.actions(now, dt, horizon)).reshape(n * s, horizon, 2)
        ac = float(schedule.alphas_cumprod[total - 1])
        x = math.sqrt(ac) * start + math.sqrt(1 - ac) * x
    for k, i in enumerate(reversed(range(total))):
        clean = guide and options.mode == "clean" and i > 0
        through = clean and options.through_denoiser
        x_blocks = [b.detach().requires_grad_(through) for b in x.tensor_split(chunks)]
        x0_blocks = denoise(x_blocks, i, through)
        x0 = torch.cat([b.detach() for b in x0_blocks])
        if clean:  # the gradient of J on x0, taken through the denoiser w.r.t. x_t (or on x0 only), off x0
            grad = _loss_gradient(objectives, plans, x0)
            if grad is not None:
                x0 = x0 - options.guidance_scale * (through_denoiser(x_blocks, x0_blocks, grad) if through else grad)
        mean, std = stepper.step(x0, x, i)
        if guide and options.mode == "noisy" and i > 0:
            grad = _loss_gradient(objectives, plans, mean)
            if grad is not None:
                mean = mean - options.noisy_factor * _noisy_scale(options.noisy_scale, stepper, std, i) * grad
        x = mean + std * torch.randn(x.shape, generator=gen) if i > 0 and std > 0 else mean
        progress.report((k + 1) / total, f"denoising step {k + 1}/{total}")
    with torch.no_grad():
        unedited = plans(x)
    return _finish(unedited, objectives, options, finalise, s)


def _finish(unedited: Plans, objectives, options: SamplerOptions, finalise, s: int) -> SampleResult:
    """The denoised plans edited (`finalise`), scored and chosen from."""
    n = len(unedited.start)
    with torch.no_grad():
        final = unedited
        if finalise is not None:
            final = finalise(final)
        losses = {**evaluate([o for o in objectives if not o.unedited], final),
                  **evaluate([o for o in objectives if o.unedited], unedited)}
        losses = {k: v.detach() for k, v in losses.items()}
    scored = [o for o in objectives if o.select]
    scored_losses = {o.name: losses[o.name] for o in scored}
    chosen = choose(scored_losses, n, s, options.mode != "none")
    coupled = [name for name in SCENE_WIDE if name in scored_losses]
    if options.selection == "joint" and options.mode != "none" and coupled:
        chosen = choose_jointly(scored, final, scored_losses, coupled, chosen)
    return SampleResult(positions=final.positions.numpy(), headings=final.headings.numpy(),
                        speeds=final.speeds.numpy(), losses={k: v.numpy() for k, v in losses.items()},
                        chosen=chosen)


def _loss_gradient(objectives, plans, actions: torch.Tensor) -> Optional[torch.Tensor]:
    """dJ/d(actions) of the guidance J on their plans; None when no objective is active (e.g. no footprint
    touches an obstacle)."""
    at = actions.detach().requires_grad_(True)
    with torch.enable_grad():
        loss = total_loss(objectives, plans(at))
    if not isinstance(loss, torch.Tensor) or not loss.requires_grad:
        return None
    return torch.autograd.grad(loss, at)[0]


def _noisy_scale(kind: str, stepper: Stepper, std: float, i: int) -> float:
    return {"x0": lambda: stepper.x0_coefficient(i), "variance": lambda: std ** 2, "none": lambda: 1.0}[kind]()


def choose(losses: dict[str, torch.Tensor], n: int, s: int, filtering: bool) -> np.ndarray:
    """Per agent the sample with the lowest summed loss, or one index for the whole scene when a loss
    couples agents; sample 0 without filtering or without losses."""
    if not filtering or not losses:
        return np.zeros(n, dtype=np.int64)
    total = sum(losses.values())  # (N, S)
    if any(name in losses for name in SCENE_WIDE):
        return np.full(n, int(total.sum(0).argmin()), dtype=np.int64)
    return total.argmin(1).numpy().astype(np.int64)
