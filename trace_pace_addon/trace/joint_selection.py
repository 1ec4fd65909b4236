"""Joint choice of one sample per agent when losses couple agents (agent avoidance, social groups).

The reference filters such scenes with one sample index for everyone: sample k of every agent, whose
collisions the guidance saw together. With many agents no single index is good for all of them (on the
demo scene the chosen index left agents 10x further from their sub-goals than their best sample). Here
that choice is only the start: then each agent in turn takes the sample that minimises the scene's total
loss given the others' current samples (coordinate descent on the same summed loss the reference
filters by, so the total never goes up; groups of three or more draw a random member to keep close to,
as the reference does, which makes their share noisy), for a few sweeps or until nothing changes. Coupled losses are
re-evaluated with the objectives' own loss functions, so avoidance between mixed indices is checked as
exactly as within one index.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from .guidance import Objective, Plans, evaluate

SWEEPS = 3


def scene_total(objectives: Sequence[Objective], plans: Plans, losses: dict[str, torch.Tensor],
                coupled_names: Sequence[str], chosen: np.ndarray) -> float:
    """Summed loss of a joint choice: the agents' own losses plus the coupled losses evaluated on it."""
    coupled = evaluate([o for o in objectives if o.name in coupled_names], _fixed(plans, chosen))
    own = _independent(losses, coupled_names)[np.arange(len(chosen)), chosen]
    return float(own.sum() + sum(v[:, 0].sum() for v in coupled.values()))


@torch.no_grad()
def choose_jointly(objectives: Sequence[Objective], plans: Plans, losses: dict[str, torch.Tensor],
                   coupled_names: Sequence[str], start: np.ndarray, sweeps: int = SWEEPS) -> np.ndarray:
    """(N,) sample per agent, starting from `start` (the scene-wide index). `losses` (name -> (N, S)) are
    those of `plans`; the ones named in `coupled_names` are recomputed for every candidate: from their pair
    terms where the objective has them (agent avoidance: one column update per change), otherwise by
    evaluating the objective on the whole scene for each agent's candidates."""
    coupled = [o for o in objectives if o.name in coupled_names]
    paired = [o for o in coupled if o.pairs is not None]
    generic = [o for o in coupled if o.pairs is None]
    independent = _independent(losses, coupled_names)
    n, s = independent.shape
    chosen = start.astype(np.int64).copy()
    if n < 2 or not coupled:
        return chosen
    everyone = torch.arange(n)

    def pair_terms(cols: torch.Tensor) -> torch.Tensor:  # (N, S, len(cols)) against the chosen plans of cols
        fixed = plans.positions[cols, torch.as_tensor(chosen[cols.numpy()])]
        return sum(o.pairs(plans.positions, fixed, cols) for o in paired)

    pairs = pair_terms(everyone) if paired else None
    for _ in range(sweeps):
        changed = False
        for i in range(n):
            cost = independent[i].clone()
            if pairs is not None:
                cost += 2 * pairs[i].sum(-1)  # symmetric terms: agent i's loss and each partner's share
            if generic:
                cost += sum(v.sum(0) for v in evaluate(generic, _fixed(plans, chosen, vary=i)).values())
            best = int(torch.argmin(cost))
            if cost[best] < cost[chosen[i]] - 1e-9:
                chosen[i], changed = best, True
                if pairs is not None:
                    pairs[:, :, i] = pair_terms(torch.tensor([i]))[:, :, 0]
        if not changed:
            break
    return chosen


def _independent(losses: dict[str, torch.Tensor], coupled_names: Sequence[str]) -> torch.Tensor:
    return sum((v for k, v in losses.items() if k not in coupled_names), torch.zeros_like(next(iter(losses.values()))))


def _fixed(plans: Plans, chosen: np.ndarray, vary: int | None = None) -> Plans:
    """Plans in which every agent repeats its chosen sample S times, except agent `vary`, which keeps its
    S samples."""
    idx = torch.as_tensor(chosen)
    rows = torch.arange(len(chosen))

    def fixed(x: torch.Tensor) -> torch.Tensor:
        out = x[rows, idx].unsqueeze(1).expand_as(x).clone()
        if vary is not None:
            out[vary] = x[vary]
        return out

    return Plans(positions=fixed(plans.positions), headings=fixed(plans.headings), speeds=fixed(plans.speeds),
                 start=plans.start, dt=plans.dt)
