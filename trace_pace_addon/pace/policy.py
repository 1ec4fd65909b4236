"""Actor-critic for the physics controller: Gaussian MLP actor, MLP critic, running observation normaliser.

Small nets ([512, 256], ELU) as measured in reference/PACER.md for this machine (PACER's [2048, 1024]
cost 3x the samples per second). The critic is V(observation); `value.py` exposes it as a function of
the plan for TRACE's value guidance.
"""
from __future__ import annotations

import torch
from torch import nn


class RunningNorm(nn.Module):
    """Observation mean / variance over all samples seen (Chan's parallel update), clipped to +-5 std."""

    def __init__(self, size: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("var", torch.ones(size))
        self.register_buffer("count", torch.tensor(1e-4))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        batch_mean, batch_var, n = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        total = self.count + n
        delta = batch_mean - self.mean
        self.mean += delta * n / total
        self.var = (self.var * self.count + batch_var * n + delta ** 2 * self.count * n / total) / total
        self.count = total

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.clamp((x - self.mean) / torch.sqrt(self.var + 1e-8), -5.0, 5.0)


def mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.ELU()]
    return nn.Sequential(*layers[:-1])


class ActorCritic(nn.Module):
    def __init__(self, obs_size: int, act_size: int, hidden=(512, 256), init_log_std: float = -1.0):
        super().__init__()
        self.obs_size, self.act_size, self.hidden = obs_size, act_size, tuple(hidden)
        self.norm = RunningNorm(obs_size)
        self.actor = mlp([obs_size, *hidden, act_size])
        self.critic = mlp([obs_size, *hidden, 1])
        self.log_std = nn.Parameter(torch.full((act_size,), float(init_log_std)))
        with torch.no_grad():  # start from the reference: near-zero residuals
            self.actor[-1].weight.mul_(0.01)
            self.actor[-1].bias.zero_()

    def distribution(self, obs: torch.Tensor) -> torch.distributions.Normal:
        mean = self.actor(self.norm(obs))
        return torch.distributions.Normal(mean, self.log_std.exp().expand_as(mean))

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(self.norm(obs)).squeeze(-1)

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        dist = self.distribution(obs)
        return dist.mean if deterministic else dist.sample()

    def config(self) -> dict:
        return {"obs_size": self.obs_size, "act_size": self.act_size, "hidden": list(self.hidden)}
