"""The task value V(plan, terrain, others, obstacles): how well the physics tracker will follow a plan, for TRACE's
value guidance.

PACER guides TRACE with its critic's value of the planned trajectory. Our tracker's critic sees the kinematic
reference, not the plan, so the value is its own small network, fitted to the tracker's returns: the
features are PACER's trajectory observation (10 future plan points 0.5 s apart, in the heading frame of
the body), the terrain height under each of them relative to the ground under the body and, as PACER's
crowd variant sees other agents and obstacles in its height map, the nearest other agent's plan at each
of those times and the nearest obstacle footprint edge to each point; the target is the normalised
discounted return (1 - gamma) sum gamma^k r_k of the tracker from that state, in [0, 1]. It is fitted on
procedural terrain (bodies alone), on crowds of bodies that collide, and on such crowds walking round box
obstacles, their ORCA plans at several clearances so that some pass too close and touch.

    python -m trace_pace_addon train pace-value --policy assets/pace/tracker.pt --out assets/pace/value.pt

`ValueGuidance(path, heightfield, obstacles)` is the `value_fn` of the TRACE planner: plans (N, S, T, 2) at 10 Hz ->
V (N, S), differentiable with respect to the plans (through the points, the terrain lookup, the
distances between agents' plans of the same sample and the distances to the scene's obstacles).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Optional

import numpy as np
import shapely
import torch
from torch import nn

from ..terrain import Heightfield, bilinear
from .env import EnvConfig, Tracker, TrackingEnv, heading_of_root
from .policy import mlp

DEFAULT_VALUE = Path(__file__).resolve().parents[2] / "assets" / "pace" / "value.pt"
POINTS = 10
SPACING = 0.5  # seconds between plan points (PACER's trajectory observation)
FEATURES = 3 * POINTS
OTHER_FEATURES = 3 * POINTS
OBSTACLE_FEATURES = 3 * POINTS
NEAR = 1.0  # m: the nearest other agent's (or obstacle's) closeness at a plan point is exp(-(d / NEAR)^2)
GAMMA = 0.99


class TaskValue(nn.Module):
    """`others` / `obstacles`: it also reads the nearest other agent / obstacle per plan point (files from
    before it could are not)."""

    def __init__(self, hidden=(128, 128), others: bool = True, obstacles: bool = True):
        super().__init__()
        self.hidden, self.others, self.obstacles = tuple(hidden), others, obstacles
        self.net = mlp([FEATURES + OTHER_FEATURES * others + OBSTACLE_FEATURES * obstacles, *hidden, 1])

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(features)).squeeze(-1)


def features(points: torch.Tensor, heights: torch.Tensor, others: Optional[torch.Tensor] = None,
             obstacles: Optional[torch.Tensor] = None) -> torch.Tensor:
    """(..., 10, 2) plan points in the heading frame, (..., 10) their terrain height above the body's ground and,
    for a value that reads them, (..., 10, 3) the nearest other agent per point (`nearest_other`) and
    (..., 10, 3) the nearest obstacle (`nearest_obstacle`)."""
    parts = [points.flatten(-2) / 5.0, heights * 2.0] + [f.flatten(-2) for f in (others, obstacles) if f is not None]
    return torch.cat(parts, dim=-1)


def _closeness_and_direction(off: torch.Tensor, d: torch.Tensor, cos, sin) -> torch.Tensor:
    """(..., 10, 3): closeness exp(-(d / NEAR)^2) and closeness times the unit vector `off` (softened within
    0.3 m) turned into the heading frame."""
    close = torch.exp(-(d / NEAR) ** 2)
    unit = off / torch.sqrt(d ** 2 + 0.01)[..., None]  # a unit vector beyond 0.3 m, going to 0 smoothly at 0
    c, s = cos[..., None], sin[..., None]
    local = torch.stack([c * unit[..., 0] + s * unit[..., 1], -s * unit[..., 0] + c * unit[..., 1]], -1)
    return torch.cat([close[..., None], close[..., None] * local], dim=-1)


def nearest_other(points: torch.Tensor, others: torch.Tensor, present: torch.Tensor, cos, sin) -> torch.Tensor:
    """The nearest other agent at each plan point: (..., 10, 3) closeness c = exp(-(d / NEAR)^2) and c times
    the direction to it in the heading frame (a unit vector, softened within 0.3 m); zeros where none is.

    points (..., 10, 2) and others (..., K, 10, 2): world positions at the same times; present (..., K) bool;
    cos, sin (...): of the heading."""
    off = others - points.unsqueeze(-3)  # (..., K, 10, 2)
    dist = torch.sqrt((off ** 2).sum(-1) + 1e-12)
    dist = dist.masked_fill(~present[..., None], 1e3)  # finite: exp(-d^2) and its gradient stay exactly 0
    d, k = dist.min(dim=-2)  # (..., 10)
    off = torch.gather(off, -3, k[..., None, :, None].expand(*k.shape[:-1], 1, k.shape[-1], 2)).squeeze(-3)
    return _closeness_and_direction(off, d, cos, sin)


class ObstacleEdges:
    """Obstacle footprints as edges, for `nearest_obstacle`: (M, 2) edge starts and ends, and the footprints
    as one shapely geometry (for the inside test)."""

    def __init__(self, polygons=()):
        rings = [np.asarray(poly, float).reshape(-1, 2) for poly in polygons]
        self.count = len(rings)
        self.a = torch.as_tensor(np.concatenate(rings) if rings else np.zeros((0, 2)))
        self.b = torch.as_tensor(np.concatenate([np.roll(r, -1, axis=0) for r in rings]) if rings else np.zeros((0, 2)))
        self.area = shapely.union_all([shapely.Polygon(r) for r in rings])


def nearest_obstacle(points: torch.Tensor, edges: ObstacleEdges, cos, sin) -> torch.Tensor:
    """The nearest obstacle at each plan point: (..., 10, 3) as `nearest_other` gives, from the distance to the
    nearest footprint edge (0 inside a footprint: closeness 1); zeros where there are no obstacles.

    points (..., 10, 2) world positions; cos, sin (...): of the heading. Differentiable in the points."""
    if edges.count == 0:
        return points.new_zeros(*points.shape[:-1], 3)
    a, b = edges.a.to(points.dtype), edges.b.to(points.dtype)
    ab = b - a  # (M, 2)
    ap = points[..., None, :] - a  # (..., 10, M, 2)
    t = ((ap * ab).sum(-1) / (ab ** 2).sum(-1).clamp_min(1e-12)).clamp(0, 1)
    off = a + t[..., None] * ab - points[..., None, :]  # from the point to its nearest place on each edge
    dist = torch.sqrt((off ** 2).sum(-1) + 1e-12)
    d, k = dist.min(dim=-1)  # (..., 10)
    off = torch.gather(off, -2, k[..., None, None].expand(*k.shape, 1, 2)).squeeze(-2)
    xy = points.detach().numpy()
    inside = torch.from_numpy(shapely.contains_xy(edges.area, xy[..., 0], xy[..., 1]))
    return _closeness_and_direction(off, torch.where(inside, torch.zeros_like(d), d), cos, sin)


def _torch_heights(hf: Heightfield, xy: torch.Tensor) -> torch.Tensor:
    """Bilinear terrain heights at (..., 2) world points, differentiable in xy (clamped at the edges)."""
    return bilinear(torch.as_tensor(hf.heights, dtype=xy.dtype), (xy[..., 0] - hf.origin[0]) / hf.cell,
                    (xy[..., 1] - hf.origin[1]) / hf.cell)


def load_value(path) -> TaskValue:
    from ..assets_check import verify_asset
    from ..errors import UNREADABLE, unreadable_asset
    verify_asset(path)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
        value = TaskValue(data["hidden"], bool(data.get("others", False)), bool(data.get("obstacles", False)))
        value.load_state_dict(data["model"])
    except UNREADABLE as e:
        raise unreadable_asset("task value", path, e, "restore it (git checkout assets/pace) or make it with "
                               "train pace-value") from None
    value.eval()
    return value


class ValueGuidance:
    """TRACE's `value_fn`: V of every sampled plan, from the body at the plan's start, facing its first heading.
    `obstacles`: the scene's footprints (XY polygons), for a value that reads them."""

    def __init__(self, path, heightfield: Optional[Heightfield] = None, obstacles=()):
        self.value = load_value(path)
        for p in self.value.parameters():
            p.requires_grad_(False)
        self.heightfield = heightfield or Heightfield.flat()
        self.edges = ObstacleEdges(obstacles)

    def __call__(self, plans) -> torch.Tensor:
        pos = plans.positions  # (N, S, T, 2), frame k at now + (k + 1) dt
        steps = pos.shape[-2]
        idx = torch.clamp(torch.round(torch.arange(1, POINTS + 1) * SPACING / plans.dt).long() - 1, max=steps - 1)
        start = plans.start[:, None, None, :].to(pos.dtype)
        rel = pos[..., idx, :] - start
        heading = plans.headings[..., :1].detach()
        c, s = torch.cos(heading), torch.sin(heading)
        local = torch.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]], -1)
        ground = _torch_heights(self.heightfield, plans.start.to(pos.dtype))[:, None, None]
        points = pos[..., idx, :]  # (N, S, 10, 2)
        heights = _torch_heights(self.heightfield, points) - ground
        others = None
        if self.value.others:  # agent i's sample s against every other agent's sample s, as agent avoidance does
            n = len(points)
            across = points.transpose(0, 1).unsqueeze(0).expand(n, -1, -1, -1, -1)  # (N, S, N, 10, 2)
            present = ~torch.eye(n, dtype=torch.bool)[:, None, :].expand(-1, points.shape[1], -1)
            others = nearest_other(points, across, present, c[..., 0], s[..., 0])
        obstacles = nearest_obstacle(points, self.edges, c[..., 0], s[..., 0]) if self.value.obstacles else None
        return self.value(features(local, heights, others, obstacles))


# ---------------------------------------------------------------- fitting to the tracker's returns


def trajectory_observation(tracker: Tracker) -> tuple[np.ndarray, np.ndarray]:
    """PACER's trajectory observation of every humanoid: its plan's next POINTS points (N, 10, 2) in its
    heading frame, and their terrain height above the ground under it (N, 10), from its current frame."""
    pos, quat = tracker.state()[:2]
    heading = heading_of_root(quat)
    pts = plan_points(tracker)
    rel = pts - pos[:, None, :2]
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    local = np.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]], -1)
    hf = tracker.world.heightfield
    return local, hf.height_at(pts) - hf.height_at(pos[:, :2])[:, None]


def plan_points(tracker: Tracker) -> np.ndarray:
    """(N, 10, 2) world points of every humanoid's plan, 0.5 s apart from its current frame."""
    t = tracker.frame / 30.0
    plan = tracker.bank.plan_positions[tracker.clip]
    idx = np.minimum(np.round((t[:, None] + SPACING * np.arange(1, POINTS + 1)) * 10).astype(int), plan.shape[1] - 1)
    return plan[np.arange(len(idx))[:, None], idx]


def _env_features(env: TrackingEnv, edges: ObstacleEdges) -> np.ndarray:
    """Features of every env's plan from its current frame, in its body's heading frame, with the nearest
    member of its crowd (bodies alone have none) and the nearest of the world's obstacles `edges`."""
    local, heights = trajectory_observation(env)
    n, k = env.config.num_envs, max(env.config.crowd, 1)
    points = torch.from_numpy(plan_points(env)).view(n // k, k, POINTS, 2)
    across = points.unsqueeze(1).expand(-1, k, -1, -1, -1)  # (groups, k, k, 10, 2)
    present = ~torch.eye(k, dtype=torch.bool).expand(n // k, -1, -1)
    heading = torch.from_numpy(heading_of_root(env.state()[1])).view(n // k, k)
    cos, sin = torch.cos(heading), torch.sin(heading)
    others = nearest_other(points, across, present, cos, sin).view(n, POINTS, 3)
    obstacles = nearest_obstacle(points, edges, cos, sin).view(n, POINTS, 3)
    return features(torch.from_numpy(local), torch.from_numpy(heights), others,
                    obstacles).numpy().astype(np.float32)


def collect(policy_path, steps: int, envs: int, terrain_tiles: int, seed: int, crowd: int = 0,
            crowd_clearance: float = 0.5, obstacles: int = 0):
    """Features, rewards and episode ends (steps, envs) of the tracker in one training world."""
    from .follow import load_tracker
    policy, meta = load_tracker(policy_path)
    from .train import assist_cap_scales
    env = TrackingEnv(EnvConfig(num_envs=envs, clips_per_body=4, terrain_tiles=terrain_tiles,
                                assist_cap_scales=assist_cap_scales(meta), crowd=crowd,
                                crowd_clearance=crowd_clearance, obstacles=obstacles, seed=seed))
    env.assist = float(meta.get("run_assist", meta.get("assist", 0.0)))
    edges = ObstacleEdges([o for group in env.crowd_obstacles for o in group])
    obs = env.reset()
    feats, rewards, ends = [], [], []
    for _ in range(steps):
        feats.append(_env_features(env, edges))
        with torch.no_grad():
            action = policy.act(torch.from_numpy(obs), deterministic=True).numpy()
        obs, reward, term, trunc, _ = env.step(action)
        rewards.append(np.where(term, 0.0, reward))  # a failed step earns nothing
        ends.append(np.where(term, FAILED, np.where(trunc, CUT, 0)))
    return np.stack(feats), np.stack(rewards), np.stack(ends)


MIN_SAMPLES = 50  # trustworthy returns needed to fit and hold some out
FAILED, CUT = 1, 2  # how an episode ended at a step: the body failed (the return is exact), or a time limit


def discounted(rewards: np.ndarray, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised returns per (step, env) and which are trustworthy (a failure ends them, or at least
    2 / (1 - gamma) steps of their future were seen before a time limit or the end of the data)."""
    ret = np.zeros_like(rewards, dtype=np.float64)
    running = np.zeros(rewards.shape[1])
    seen = np.zeros(rewards.shape[1])
    valid = np.zeros(rewards.shape, bool)
    for t in reversed(range(len(rewards))):
        running = np.where(ends[t] > 0, 0.0, running)
        seen = np.where(ends[t] == FAILED, 1e9, np.where(ends[t] == CUT, 1, seen + 1))
        running = rewards[t] + GAMMA * running
        ret[t] = running
        valid[t] = seen > 2.0 / (1 - GAMMA)
    return (1 - GAMMA) * ret, valid


def fit(feats, targets, epochs: int = 30, seed: int = 0, obstacles: bool = True) -> tuple[TaskValue, float]:
    """A value fitted to `feats` (`_env_features`; without `obstacles`, its columns before the obstacle ones)."""
    torch.manual_seed(seed)
    value = TaskValue(others=True, obstacles=obstacles)
    x, y = torch.from_numpy(feats), torch.from_numpy(targets.astype(np.float32))
    order = torch.randperm(len(x))
    split = int(0.9 * len(x))
    train, held = order[:split], order[split:]
    opt = torch.optim.Adam(value.parameters(), lr=1e-3)
    for _ in range(epochs):
        for batch in torch.randperm(split).split(512):
            rows = train[batch]
            loss = ((value(x[rows]) - y[rows]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        held_mse = float(((value(x[held]) - y[held]) ** 2).mean())
    return value, held_mse


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m trace_pace_addon train pace-value", description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", default=None, help="tracker weights (default assets/pace/tracker.pt)")
    p.add_argument("--out", required=True)
    p.add_argument("--steps", type=int, default=1500, help="control steps per env (30 Hz), in every world")
    p.add_argument("--envs", type=int, default=64, help="bodies per world")
    p.add_argument("--terrain-tiles", type=int, default=6)
    p.add_argument("--terrain-worlds", type=int, default=3,
                   help="procedural terrain worlds (bodies alone), each with its own terrain and bodies")
    p.add_argument("--crowd", type=int, default=8, help="bodies per crowd in the crowd worlds (0: no crowd worlds)")
    p.add_argument("--crowd-clearances", default="0.3,0.4,0.5",
                   help="one crowd world per ORCA disc radius (m) of its plans: the smaller, the more bodies touch")
    p.add_argument("--obstacles", type=int, default=3,
                   help="box obstacles in every crowd's square of the obstacle worlds (0: no obstacle worlds)")
    p.add_argument("--obstacle-clearances", default="0.25,0.3,0.4",
                   help="one obstacle world (crowds walking round obstacles) per ORCA disc radius (m) of its plans")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    radii = lambda text: [float(c) for c in text.split(",") if c.strip()] if args.crowd else []  # noqa: E731
    clearances, obstacle_clearances = radii(args.crowd_clearances), radii(args.obstacle_clearances)
    if not args.obstacles:
        obstacle_clearances = []
    if (clearances or obstacle_clearances) and args.envs % args.crowd:
        p.error(f"--envs ({args.envs}) must be a multiple of --crowd ({args.crowd})")
    torch.set_num_threads(1)
    start = time.time()
    worlds = ([dict(terrain_tiles=args.terrain_tiles)] * args.terrain_worlds
              + [dict(terrain_tiles=0, crowd=args.crowd, crowd_clearance=c) for c in clearances]
              + [dict(terrain_tiles=0, crowd=args.crowd, crowd_clearance=c, obstacles=args.obstacles)
                 for c in obstacle_clearances])
    xs, ys, touched = [], [], {}
    for k, world in enumerate(worlds):
        feats, rewards, ends = collect(args.policy, args.steps, args.envs, seed=args.seed + k, **world)
        targets, valid = discounted(rewards, ends)
        xs.append(feats[valid])
        ys.append(targets[valid])
        if "crowd" in world:  # how often a body failed there: the value's evidence about others and obstacles
            name = f"{'obstacles' if world.get('obstacles') else 'crowd'} {world['crowd_clearance']}"
            touched[name] = round(float((ends == FAILED).sum()) / ends.size * 300, 2)
    x, y = np.concatenate(xs), np.concatenate(ys)
    if len(x) < MIN_SAMPLES:
        raise SystemExit(f"train pace-value: only {len(x)} returns with enough future seen; use --steps above "
                         f"{int(2 / (1 - GAMMA))} (a return needs that many steps after it)")
    reads_obstacles = bool(obstacle_clearances)  # without obstacle worlds, a value as before them
    value, held_mse = fit(x if reads_obstacles else x[:, :FEATURES + OTHER_FEATURES], y, obstacles=reads_obstacles)
    baseline = float(np.mean((y - y.mean()) ** 2))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    info = {"samples": int(len(x)), "held_out_mse": held_mse, "constant_mse": baseline, "gamma": GAMMA,
            "failures_per_10s": touched, "minutes": round((time.time() - start) / 60, 1),
            "command": "train pace-value " + " ".join(argv or [])}
    torch.save({"model": value.state_dict(), "hidden": list(value.hidden), "others": value.others,
                "obstacles": value.obstacles, "info": json.dumps(info)}, out)
    from ..assets_check import update_checksums
    update_checksums(out.parent)  # a value written into assets/ passes verify_asset on load
    print(json.dumps(info))
    return 0
