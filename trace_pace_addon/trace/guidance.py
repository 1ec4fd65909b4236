"""Guidance objectives: each a small differentiable function of the planned trajectories -> loss per
(agent, sample), zero when the objective is met. Positions are world-frame metres, (N, S, T, 2) for N
agents x S samples x T future steps (t = 1..T; the current state is t = 0).

`Plans` bundles what the losses read; `Objective` pairs a loss with its weight; `total_loss` forms the
guidance J = sum_g alpha_g * mean_{agents x samples} L_g, as the reference implementation does.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ..terrain import bilinear
from .weights import DEFAULT_WEIGHTS, REFERENCE_STEPS, weights_for_steps  # noqa: F401 (the guidance API)

GROUP_DISTANCE = 1.5  # metres between group members
GROUP_RANDOM_MEMBER = 0.3  # probability of keeping distance to a random member instead of the nearest
URGENCY = 0.7
MIN_PROGRESS = 0.5  # metres


@dataclass
class Plans:
    positions: torch.Tensor  # (N, S, T, 2) world
    headings: torch.Tensor  # (N, S, T) world
    speeds: torch.Tensor  # (N, S, T)
    start: torch.Tensor  # (N, 2) current world positions
    dt: float


@dataclass
class Objective:
    name: str
    weight: float
    loss: Callable[[Plans], torch.Tensor]  # -> (N, S)
    agents: Optional[torch.Tensor] = None  # (N,) bool: which agents the loss applies to; None = all
    select: bool = True  # also counted when choosing among the samples (filtering); False = guidance only
    unedited: bool = False  # scored on the samples before the planner's path edits (`finalise`)
    # for losses that couple agents through symmetric pair terms (agent avoidance): samples (N, S, T, 2),
    # fixed plans (K, T, 2) of the agents `cols` (K,) -> (N, S, K) pair terms, zero where an agent meets
    # itself; the loss of agent i is the sum of its pair terms. Lets the joint choice update in O(N S T).
    pairs: Optional[Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]] = None


def evaluate(objectives: Sequence[Objective], plans: Plans) -> dict[str, torch.Tensor]:
    """Unweighted loss per objective, (N, S), zero for agents an objective does not apply to."""
    out = {}
    for o in objectives:
        value = o.loss(plans)
        if o.agents is not None:
            value = value * o.agents.to(value.dtype)[:, None]
        out[o.name] = value
    return out


def total_loss(objectives: Sequence[Objective], plans: Plans) -> torch.Tensor:
    losses = evaluate(objectives, plans)
    return sum(o.weight * losses[o.name].mean() for o in objectives)


def _dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.sqrt(((a - b) ** 2).sum(-1) + 1e-12)  # smooth at 0, so coincident points give no NaN


# ---------------------------------------------------------------- waypoints


def waypoint_any_time(positions: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Softmin-weighted (weights not detached) mean over t of the squared distance to `goal` (N, 2)."""
    d = _dist(positions, goal[:, None, None])
    return (F.softmin(d, dim=-1) * d ** 2).mean(-1)


def waypoint_at_time(positions: torch.Tensor, goal: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
    """Distance at future step index `step` (N,) (0 = t + dt) to `goal` (N, 2)."""
    idx = step.long().clamp(0, positions.shape[2] - 1)[:, None, None, None].expand(-1, positions.shape[1], 1, 2)
    return _dist(positions.gather(2, idx)[:, :, 0], goal[:, None])


def waypoint_path(positions: torch.Tensor, points: torch.Tensor, steps: torch.Tensor, slack: float = 0.0) -> torch.Tensor:
    """Mean distance beyond `slack` metres at the future step indices `steps` (K,) to `points` (N, K, 2):
    where a route puts the agent at several times of the horizon (ours: a timed path, so the part of a
    plan that is executed follows the route and its speed, not only the plan's end; the slack leaves room
    to step aside for others)."""
    at = positions[:, :, steps.long().clamp(0, positions.shape[2] - 1)]  # (N, S, K, 2)
    return F.relu(_dist(at, points[:, None]) - slack).mean(-1)


STAY_SPEED = 0.5  # seconds: in the stay loss, 1 m/s after arrival costs as much as standing 0.5 m off


def waypoint_stay(positions: torch.Tensor, speeds: torch.Tensor, goal: torch.Tensor, from_step: torch.Tensor) -> torch.Tensor:
    """Stay: the at-time distance to `goal` (N, 2) at every future step from `from_step` (N,) on, plus
    STAY_SPEED x the speed there, averaged over those steps. Ours, for an agent past its final waypoint
    (the planner uses from_step = 0; a later from_step held plans back from arriving)."""
    t = torch.arange(positions.shape[2])
    after = (t[None] >= from_step.long().clamp(0, positions.shape[2] - 1)[:, None]).to(positions.dtype)  # (N, T)
    cost = _dist(positions, goal[:, None, None]) + STAY_SPEED * speeds.abs()
    return (cost * after[:, None]).sum(-1) / after.sum(-1)[:, None]


def speed_after_arrival(positions: torch.Tensor, speeds: torch.Tensor, goal: torch.Tensor, radius: float) -> torch.Tensor:
    """Low-speed objective after arrival: mean over t of the speed at the steps from the first one within
    `radius` of `goal` (N, 2) on (that indicator detached, so it never holds a plan back from arriving)."""
    with torch.no_grad():
        arrived = torch.cummax((_dist(positions, goal[:, None, None]) < radius).to(positions.dtype), dim=-1).values
    return (arrived * speeds.abs()).mean(-1)


def global_waypoint(positions: torch.Tensor, start: torch.Tensor, goal: torch.Tensor, pref_speed: torch.Tensor,
                    dt: float) -> torch.Tensor:
    """Beyond the horizon's reach (T dt v_pref), a hinge on progress toward `goal`; within it, any-time."""
    reach = positions.shape[2] * dt * pref_speed  # (N,)
    progress = _dist(start, goal)[:, None] - _dist(positions[:, :, -1], goal[:, None])
    wanted = torch.clamp(URGENCY * reach, min=MIN_PROGRESS)[:, None]
    hinge = F.relu(wanted - progress)
    near = (_dist(start, goal) < reach)[:, None]
    return torch.where(near, waypoint_any_time(positions, goal), hinge)


# ---------------------------------------------------------------- avoidance


def agent_collision(positions: torch.Tensor, radii: torch.Tensor, buffer) -> torch.Tensor:
    """Sum over t and other agents j of [d <= thr] (1 - d / thr), thr = r_i + r_j + buffer; sample n vs n.
    `buffer`: metres, or (N, N) per pair (ours: agents sharing a final spot stand closer)."""
    n = positions.shape[0]
    d = _dist(positions[:, None], positions[None])  # (N, N, S, T)
    thr = (radii[:, None] + radii[None] + buffer)[:, :, None, None]
    pen = torch.where(d <= thr, 1 - d / thr, torch.zeros_like(d))
    pen = pen * (1 - torch.eye(n, dtype=pen.dtype))[:, :, None, None]
    return pen.sum(dim=(1, 3))


PAIR_BLOCK = 32  # agents per block in agent_collision_pairs (bounds its (block, S, K, T) tensor)


def agent_collision_pairs(positions: torch.Tensor, fixed: torch.Tensor, cols: torch.Tensor, radii: torch.Tensor,
                          buffer) -> torch.Tensor:
    """agent_collision's terms of agent i's samples (N, S, T, 2) against the fixed plans (K, T, 2) of agents
    `cols`: (N, S, K), summed over t; zero where i is the agent of that column."""
    n, s = positions.shape[:2]
    out = positions.new_zeros(n, s, len(cols))
    for a in range(0, n, PAIR_BLOCK):
        b = slice(a, a + PAIR_BLOCK)
        d = _dist(positions[b, :, None], fixed[None, None])  # (block, S, K, T)
        gap = buffer[b][:, cols] if isinstance(buffer, torch.Tensor) else buffer
        thr = (radii[b, None] + radii[cols][None] + gap)[:, None, :, None]
        out[b] = torch.where(d <= thr, 1 - d / thr, torch.zeros_like(d)).sum(-1)
    same = torch.arange(n)[:, None] == cols[None]  # (N, K)
    return out.masked_fill(same[:, None, :], 0.0)


def agent_avoidance(weight: float, radii: torch.Tensor, buffer) -> Objective:
    """The agent-avoidance objective, with its pair terms for the joint sample choice."""
    return Objective("agent_avoidance", weight, lambda p: agent_collision(p.positions, radii, buffer),
                     pairs=lambda pos, fixed, cols: agent_collision_pairs(pos, fixed, cols, radii, buffer))


FOOTPRINT_N = 10  # 10 x 10 points per footprint, as the reference


def _unit_grid(dtype) -> torch.Tensor:
    g = torch.linspace(-0.5, 0.5, FOOTPRINT_N, dtype=dtype)
    gx, gy = torch.meshgrid(g, g, indexing="ij")
    return torch.stack([gx.reshape(-1), gy.reshape(-1)], -1)  # (P, 2): i along the length, j across


def footprint(positions: torch.Tensor, headings: torch.Tensor, length: torch.Tensor, width: torch.Tensor) -> torch.Tensor:
    """(..., P, 2) points over each box footprint (the torch twin of maps.footprint_points); positions
    (..., 2), headings / length / width (...)."""
    grid = _unit_grid(positions.dtype)
    lx, ly = grid[:, 0] * length[..., None], grid[:, 1] * width[..., None]
    c, s = torch.cos(headings)[..., None], torch.sin(headings)[..., None]
    return torch.stack([positions[..., 0:1] + lx * c - ly * s, positions[..., 1:2] + lx * s + ly * c], -1)


def _nearest_on(on: torch.Tensor, length: torch.Tensor, width: torch.Tensor) -> torch.Tensor:
    """(K, P) index of the nearest walkable footprint point to each point. Distances inside a footprint
    depend only on its size, so candidates are visited in a precomputed nearest-first order per size."""
    out = torch.empty(on.shape, dtype=torch.long)
    sizes = torch.stack([length, width], -1)
    for size in torch.unique(sizes, dim=0):
        rows = (sizes == size).all(-1)
        local = _unit_grid(torch.float64) * size.double()
        order = torch.cdist(local, local).argsort(-1)  # (P, P) candidates of point i, nearest first
        hit = on[rows][:, order]  # (k, P, P): is the r-th nearest candidate walkable?
        first = hit.to(torch.uint8).argmax(-1)  # (k, P)
        out[rows] = order[torch.arange(order.shape[0])[None, :], first]
    return out


class WalkableMap:
    """Walkable lookups on a maps.WorldRaster, plus each pixel's clearance (metres to the nearest
    non-walkable pixel) so that footprints far from any obstacle are skipped without testing 100 points,
    and each off pixel's depth (to the nearest walkable pixel) for footprints wholly off the walkable area."""

    def __init__(self, raster):
        from scipy.ndimage import distance_transform_edt

        self.raster = raster
        walkable = raster.data[0] > 0
        self.clearance_px = distance_transform_edt(walkable) if not walkable.all() else None
        self.depth_px = torch.from_numpy(distance_transform_edt(~walkable) / raster.ppm) if not walkable.all() else None

    def signed_clearance(self, points: np.ndarray) -> np.ndarray:
        """(...) `clearance` outside obstacles, minus the depth inside them (inf where there are none)."""
        p = np.asarray(points, np.float64)
        if self.clearance_px is None:
            return np.full(p.shape[:-1], np.inf)
        return np.minimum(self.clearance(p), 1e3) - self.depth(torch.from_numpy(p)).numpy()

    def outward(self, points: np.ndarray) -> np.ndarray:
        """(..., 2) unit vectors at each point (..., 2) towards more room: up the clearance outside obstacles,
        down the depth inside them (central differences a pixel apart; zero where the field is flat)."""
        if self.clearance_px is None:
            return np.zeros_like(points, dtype=np.float64)
        h, signed = 1.0 / self.raster.ppm, self.signed_clearance
        p = np.asarray(points, np.float64)
        grad = np.stack([signed(p + (h, 0.0)) - signed(p - (h, 0.0)), signed(p + (0.0, h)) - signed(p - (0.0, h))], -1)
        norm = np.linalg.norm(grad, axis=-1, keepdims=True)
        return np.where(norm > 1e-9, grad / np.maximum(norm, 1e-9), 0.0)

    def depth(self, points: torch.Tensor) -> torch.Tensor:
        """(...) metres from each point (..., 2) into the non-walkable area (0 on the walkable area), bilinear
        between pixel centres, so differentiable in the points (the gradient points deeper in)."""
        if self.depth_px is None:
            return points.new_zeros(points.shape[:-1])
        ppm, (ox, oy) = self.raster.ppm, self.raster.origin
        gx, gy = (points[..., 0] - ox) * ppm - 0.5, (points[..., 1] - oy) * ppm - 0.5  # pixel centres at + 0.5
        return bilinear(self.depth_px.to(points.dtype), gx, gy)

    def is_walkable(self, points: np.ndarray) -> np.ndarray:
        return self.raster.is_walkable(points)

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """(...) metres from each point's pixel to the nearest non-walkable pixel (inf where none / outside)."""
        if self.clearance_px is None:
            return np.full(points.shape[:-1], np.inf)
        rc = self.raster.pixel_of(points)
        h, w = self.clearance_px.shape
        inside = (rc[..., 0] >= 0) & (rc[..., 0] < h) & (rc[..., 1] >= 0) & (rc[..., 1] < w)
        out = np.full(points.shape[:-1], np.inf)
        out[inside] = self.clearance_px[rc[..., 0][inside], rc[..., 1][inside]] / self.raster.ppm
        return out


def obstacle_collision(positions: torch.Tensor, headings: torch.Tensor, length: torch.Tensor, width: torch.Tensor,
                       walkable: WalkableMap) -> torch.Tensor:
    """At steps where the footprint is partly off the walkable area: for every off point, the distance m to
    the nearest on point (gradient through the on points, the off ones detached); sum of 1 - m / diagonal.
    Where it is wholly off (no on point to pull towards: a path through the middle of a large obstacle),
    every point counts 1 plus the centre's depth in the obstacle over the diagonal, whose gradient leads
    out by the nearest side; without it such a step cost nothing, and the sample choice preferred walking
    through an obstacle to grazing it."""
    out = positions.new_zeros(positions.shape[:2])
    reach = (torch.sqrt(length ** 2 + width ** 2) / 2).numpy()[:, None, None] + 2.0 / walkable.raster.ppm
    near = torch.from_numpy(walkable.clearance(positions.detach().double().numpy()) <= reach)
    if not bool(near.any()):
        return out
    idx = near.nonzero(as_tuple=True)
    ln, wd = length[idx[0]], width[idx[0]]
    pts = footprint(positions[idx], headings[idx], ln, wd)  # (K, P, 2), only for steps near an obstacle
    on = torch.from_numpy(np.asarray(walkable.is_walkable(pts.detach().double().numpy()), dtype=bool))
    diag = torch.sqrt(length ** 2 + width ** 2)[idx[0]]
    wholly = ~on.any(-1)
    if bool(wholly.any()):
        inside = tuple(i[wholly] for i in idx)
        per_step = on.shape[-1] * (1 + walkable.depth(positions[inside]) / diag[wholly])
        out = out.index_put(inside[:2], per_step, accumulate=True)
    partly = on.any(-1) & ~on.all(-1)
    if not bool(partly.any()):
        return out
    idx = tuple(i[partly] for i in idx)
    p, m_on = pts[partly], on[partly]  # (K, P, 2), (K, P)
    pair = _nearest_on(m_on, ln[partly], wd[partly])  # a choice, not differentiated
    nearest_on = p.gather(1, pair[..., None].expand(-1, -1, 2))
    d = _dist(nearest_on, p.detach())  # gradient through the on points only
    per_step = torch.where(~m_on, 1 - d / diag[partly][:, None], torch.zeros_like(d)).sum(-1)
    return out.index_put((idx[0], idx[1]), per_step, accumulate=True)


# ---------------------------------------------------------------- groups and speed


def social_groups(positions: torch.Tensor, groups: Sequence[Sequence[int]], generator: torch.Generator) -> torch.Tensor:
    """Each non-leader member keeps 1.5 m from its nearest member (a random one with probability 0.3);
    the leader (first member) is detached, so the group forms around it. mean_t (d - 1.5)^2."""
    out = positions.new_zeros(positions.shape[:2])
    for members in groups:
        members = list(members)
        if len(members) < 2:
            continue
        pos = positions[members].clone()
        pos[0] = pos[0].detach()
        for k in range(1, len(members)):
            others = [j for j in range(len(members)) if j != k]
            d = _dist(pos[k][None], pos[others])  # (M-1, S, T)
            nearest = d.mean(-1).argmin(0)  # (S,)
            rand = torch.randint(0, len(others), nearest.shape, generator=generator)
            pick = torch.where(torch.rand(nearest.shape, generator=generator) < GROUP_RANDOM_MEMBER, rand, nearest)
            dk = d.gather(0, pick[None, :, None].expand(1, -1, d.shape[-1]))[0]
            out[members[k]] = ((dk - GROUP_DISTANCE) ** 2).mean(-1)
    return out


def target_speed(speeds: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
    return ((speeds - speed[:, None, None]) ** 2).mean(-1)


def speed_limit(speeds: torch.Tensor, limit: float) -> torch.Tensor:
    return F.relu(speeds.abs() - limit).mean(-1)


def min_speed(positions: torch.Tensor, start: torch.Tensor, v_min, dt: float) -> torch.Tensor:
    """mean_t gelu(v_min - |dp/dt|)^2 on finite-difference speeds (a hint against standing still);
    v_min a number or one per agent (N,).

    GELU dips below zero for negative inputs, so squared it would reward walking at exactly v_min over
    walking faster; clamping it at 0 keeps the loss zero for every speed >= v_min."""
    p = torch.cat([start[:, None, None].expand(-1, positions.shape[1], 1, 2), positions], 2)
    v = _dist(p[:, :, 1:], p[:, :, :-1]) / dt
    v_min = torch.as_tensor(v_min, dtype=v.dtype)
    v_min = v_min[:, None, None] if v_min.dim() == 1 else v_min
    return (F.gelu(v_min - v).clamp(min=0) ** 2).mean(-1)


def value_function(plans: Plans, value: Callable[[Plans], torch.Tensor]) -> torch.Tensor:
    """exp(-V): the hook a learned critic (PACER's) fills; `value` returns V per (agent, sample)."""
    return torch.exp(-value(plans))


def default_groups(positions: np.ndarray, headings: np.ndarray, radius: float = 3.0) -> list[list[int]]:
    """Connected components of agents within `radius` whose headings agree (cos >= 0); singletons dropped."""
    n = len(positions)
    d = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
    link = (d <= radius) & (np.cos(headings[:, None] - headings[None]) >= 0)
    label = -np.ones(n, dtype=int)
    for i in range(n):
        if label[i] >= 0:
            continue
        label[i], stack = i, [i]
        while stack:
            a = stack.pop()
            for b in np.nonzero(link[a] & (label < 0))[0]:
                label[b] = i
                stack.append(b)
    groups = [list(np.nonzero(label == g)[0]) for g in np.unique(label)]
    return [[int(i) for i in g] for g in groups if len(g) > 1]
