"""Action-space diffusion: cosine schedule, clipped unicycle rollout, normalisation, and the denoising
steps of the samplers (DDPM posterior, DDIM with stochasticity eta, DPM-Solver++(2M)).

Only the (acceleration, yaw rate) actions are diffused; states come from rolling them out from the
agent's current speed, so every trajectory the model or guidance sees is dynamically feasible.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .config import DiffusionConfig

ACCEL_RANGE = (-10.0, 8.0)  # m/s^2
SPEED_RANGE = (-10.0, 30.0)  # m/s


# ---------------------------------------------------------------- dynamics


def unicycle_rollout(actions: torch.Tensor, speed0: torch.Tensor, dt: float) -> torch.Tensor:
    """States (..., T, 6) = (x, y, v, psi, a, omega) after each of T actions (..., T, 2), from (0, 0, v0, 0).

    Integrated with cumulative sums (one pass, cheap to differentiate): speed is clipped after
    integration, which equals step-wise clipping while the speed stays inside [-10, 30] m/s, i.e. always
    for pedestrians. The yaw-rate bound max(0.1, 0.5|v|) uses the speed at the start of each step; the
    position update uses the mean of consecutive speeds along the heading at the start of the step.
    """
    accel = actions[..., 0].clamp(*ACCEL_RANGE)
    v0 = speed0.unsqueeze(-1)
    v_after = (v0 + torch.cumsum(accel, -1) * dt).clamp(*SPEED_RANGE)
    v_before = torch.cat([v0, v_after[..., :-1]], -1)
    yaw_bound = (0.5 * v_before.abs()).clamp(min=0.1)
    omega = torch.maximum(torch.minimum(actions[..., 1], yaw_bound), -yaw_bound)
    psi_after = torch.cumsum(omega, -1) * dt
    psi_before = psi_after - omega * dt
    step = 0.5 * (v_before + v_after) * dt
    x = torch.cumsum(step * torch.cos(psi_before), -1)
    y = torch.cumsum(step * torch.sin(psi_before), -1)
    return torch.stack([x, y, v_after, psi_after, accel, omega], -1)


# ---------------------------------------------------------------- normalisation


@dataclass
class Normaliser:
    """Per-dimension (x + add) / div on the 6-D state; the first two action dims are the last two."""
    add: torch.Tensor  # (6,)
    div: torch.Tensor  # (6,)

    @classmethod
    def from_lists(cls, add, div) -> "Normaliser":
        return cls(torch.tensor(add, dtype=torch.float32), torch.tensor(div, dtype=torch.float32))

    def norm(self, s: torch.Tensor) -> torch.Tensor:
        return (s + self.add) / self.div

    def norm_actions(self, a: torch.Tensor) -> torch.Tensor:
        return (a + self.add[4:]) / self.div[4:]

    def denorm_actions(self, a: torch.Tensor) -> torch.Tensor:
        return a * self.div[4:] - self.add[4:]


# ---------------------------------------------------------------- schedule


def cosine_alphas_cumprod(steps: int, s: float = 0.008, max_beta: float = 0.999) -> np.ndarray:
    t = np.arange(steps + 1, dtype=np.float64) / steps
    f = np.cos((t + s) / (1 + s) * math.pi / 2) ** 2
    betas = np.clip(1 - f[1:] / f[:-1], 0, max_beta)
    return np.cumprod(1 - betas)


class Schedule:
    """DDPM quantities over a (possibly strided) subset of the K training steps.

    With `sample_steps < K` the chain is respaced: the kept steps' cumulative alphas stay the same and the
    per-step betas are recomputed from them, so ancestral sampling stays an exact DDPM on fewer steps.
    """

    @classmethod
    def from_config(cls, cfg: DiffusionConfig, sample_steps: int | None = None) -> "Schedule":
        """The schedule a model was trained with (its config's diffusion section), sampled in `sample_steps`."""
        return cls(cfg.steps, cfg.cosine_s, cfg.max_beta, sample_steps)

    def __init__(self, steps: int = 100, s: float = 0.008, max_beta: float = 0.999, sample_steps: int | None = None):
        self.train_steps = steps
        full = cosine_alphas_cumprod(steps, s, max_beta)
        self.full_alphas_cumprod = torch.tensor(full, dtype=torch.float32)
        n = steps if sample_steps is None else int(sample_steps)
        if not 1 <= n <= steps:
            raise ValueError(f"sample_steps must be in [1, {steps}], got {sample_steps}")
        self.timesteps = np.unique(np.round(np.linspace(0, steps - 1, n)).astype(np.int64))  # ascending
        ac = full[self.timesteps]
        ac_prev = np.concatenate([[1.0], ac[:-1]])
        self.alphas_cumprod, self.alphas_cumprod_prev = ac, ac_prev  # float64, per kept step
        betas = 1 - ac / ac_prev
        self.posterior_x0 = torch.tensor(betas * np.sqrt(ac_prev) / (1 - ac), dtype=torch.float32)
        self.posterior_xt = torch.tensor((1 - ac_prev) * np.sqrt(1 - betas) / (1 - ac), dtype=torch.float32)
        var = betas * (1 - ac_prev) / (1 - ac)
        self.posterior_std = torch.tensor(np.sqrt(np.maximum(var, 1e-20)), dtype=torch.float32)
        self.posterior_std[0] = 0.0  # the last step returns the mean

    # training-time quantities use the full K-step schedule
    def q_sample(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        ac = self.full_alphas_cumprod[t].view(-1, *([1] * (x0.dim() - 1)))
        return ac.sqrt() * x0 + (1 - ac).sqrt() * noise

    def eps_from_x0(self, x_t: torch.Tensor, x0: torch.Tensor, t: int) -> torch.Tensor:
        ac = self.full_alphas_cumprod[t]
        return (x_t - ac.sqrt() * x0) / (1 - ac).sqrt()

    def x0_from_eps(self, x_t: torch.Tensor, eps: torch.Tensor, t: int) -> torch.Tensor:
        ac = self.full_alphas_cumprod[t]
        return (x_t - (1 - ac).sqrt() * eps) / ac.sqrt()

    def posterior(self, x0: torch.Tensor, x_t: torch.Tensor, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std of q(x_{prev} | x_t, x0) at position i of `timesteps`."""
        return self.posterior_x0[i] * x0 + self.posterior_xt[i] * x_t, self.posterior_std[i]


SOLVERS = ("ddpm", "ddim", "dpm2m")


class Stepper:
    """One sampling chain's update x_t -> x_prev from the predicted clean actions x0, per position i of
    `schedule.timesteps` (called from the noisiest step down to i = 0, which returns x0 itself).

    - "ddpm": the respaced DDPM posterior q(x_prev | x_t, x0) (the reference's ancestral sampler);
    - "ddim": DDIM (Song et al. 2021) with stochasticity `eta` (1 = the DDPM posterior, 0 = deterministic);
    - "dpm2m": DPM-Solver++(2M) (Lu et al. 2022), second order from this and the previous x0; `eta` > 0
      gives its SDE variant (eta = 1: the full noise of DPM-Solver++(2M) SDE).
    The eps a step uses is the one x_t and the given x0 imply, so a guided x0 moves the step as the
    reference's guided posterior does (x_t held fixed).
    """

    def __init__(self, schedule: "Schedule", solver: str = "ddpm", eta: float = 1.0):
        if solver not in SOLVERS:
            raise ValueError(f"solver: expected one of {', '.join(SOLVERS)}, got {solver!r}")
        self.schedule, self.solver, self.eta = schedule, solver, float(eta)
        self._last = None  # (x0, h) of the previous dpm2m step

    def x0_coefficient(self, i: int) -> float:
        """d x_prev / d x0 at fixed x_t (first order): how far a change of x0 moves this step's mean."""
        ac, ac_prev = self.schedule.alphas_cumprod[i], self.schedule.alphas_cumprod_prev[i]
        if self.solver == "ddpm":
            return float(self.schedule.posterior_x0[i])
        if self.solver == "ddim" or i == 0:
            var = self._ddim_variance(i) if self.solver == "ddim" else 0.0
            return float(math.sqrt(ac_prev) - math.sqrt(max(1 - ac_prev - var, 0.0)) * math.sqrt(ac / (1 - ac)))
        return float(math.sqrt(ac_prev) * -math.expm1(-self._h(ac, ac_prev) * (1 + self.eta)))

    def _ddim_variance(self, i: int) -> float:
        ac, ac_prev = self.schedule.alphas_cumprod[i], self.schedule.alphas_cumprod_prev[i]
        return self.eta ** 2 * (1 - ac_prev) / (1 - ac) * (1 - ac / ac_prev)

    @staticmethod
    def _h(ac: float, ac_prev: float) -> float:
        """Step in lambda = log(alpha / sigma)."""
        return 0.5 * (math.log(ac_prev / (1 - ac_prev)) - math.log(ac / (1 - ac)))

    def step(self, x0: torch.Tensor, x_t: torch.Tensor, i: int) -> tuple[torch.Tensor, float]:
        """Mean and std of x_prev."""
        if self.solver == "ddpm":
            mean, std = self.schedule.posterior(x0, x_t, i)
            return mean, float(std)
        ac, ac_prev = self.schedule.alphas_cumprod[i], self.schedule.alphas_cumprod_prev[i]
        if self.solver == "ddim" or i == 0:  # the last step (alpha_prev = 1) returns x0 for every solver
            var = self._ddim_variance(i) if self.solver == "ddim" and i > 0 else 0.0
            eps = (x_t - math.sqrt(ac) * x0) / math.sqrt(1 - ac)
            return math.sqrt(ac_prev) * x0 + math.sqrt(max(1 - ac_prev - var, 0.0)) * eps, math.sqrt(var)
        h = self._h(ac, ac_prev)
        d = x0
        if self._last is not None:  # second order: extrapolate x0 along lambda from the previous step
            d = x0 + (x0 - self._last[0]) * (h / (2 * self._last[1]))
        self._last = (x0, h)
        sig, sig_prev = math.sqrt(1 - ac), math.sqrt(1 - ac_prev)
        # eta = 0: the ODE step; eta = 1: the SDE step (x_t kept with e^-2h, the rest fresh noise)
        mean = sig_prev / sig * math.exp(-h * self.eta) * x_t - math.sqrt(ac_prev) * math.expm1(-h * (1 + self.eta)) * d
        return mean, sig_prev * math.sqrt(-math.expm1(-2 * h * self.eta))


def classifier_free(schedule: Schedule, x_t: torch.Tensor, x0_cond: torch.Tensor, x0_uncond: torch.Tensor,
                    t: int, w: float) -> torch.Tensor:
    """x0 from eps = (1 + w) eps_cond - w eps_uncond (mixing in noise space, as the reference does)."""
    eps = (1 + w) * schedule.eps_from_x0(x_t, x0_cond, t) - w * schedule.eps_from_x0(x_t, x0_uncond, t)
    return schedule.x0_from_eps(x_t, eps, t)
