"""The task value V(plan, terrain): how well the physics tracker will follow a plan, for TRACE's value guidance.

PACER guides TRACE with its critic's value of the planned trajectory. Our tracker's critic sees the kinematic
reference, not the plan, so the value is its own small network, fitted to the tracker's returns: the
features are PACER's trajectory observation (10 future plan points 0.5 s apart, in the heading frame of
the body) and the terrain height under each of them relative to the ground under the body; the target is
the normalised discounted return (1 - gamma) sum gamma^k r_k of the tracker from that state, in [0, 1].

    python -m trace_pace_addon train pace-value --policy assets/pace/tracker.pt --out assets/pace/value.pt

`ValueGuidance(path, heightfield)` is the `value_fn` of the TRACE planner: plans (N, S, T, 2) at 10 Hz ->
V (N, S), differentiable with respect to the plan (through the points and the terrain lookup).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from torch import nn

from ..terrain import Heightfield
from .env import EnvConfig, Tracker, TrackingEnv, heading_of_root
from .policy import mlp

DEFAULT_VALUE = Path(__file__).resolve().parents[2] / "assets" / "pace" / "value.pt"
POINTS = 10
SPACING = 0.5  # seconds between plan points (PACER's trajectory observation)
FEATURES = 3 * POINTS
GAMMA = 0.99


class TaskValue(nn.Module):
    def __init__(self, hidden=(128, 128)):
        super().__init__()
        self.hidden = tuple(hidden)
        self.net = mlp([FEATURES, *hidden, 1])

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(features)).squeeze(-1)


def features(points: torch.Tensor, heights: torch.Tensor) -> torch.Tensor:
    """(..., 10, 2) plan points in the heading frame and (..., 10) their terrain height above the body's ground."""
    return torch.cat([points.flatten(-2) / 5.0, heights * 2.0], dim=-1)


def _torch_heights(hf: Heightfield, xy: torch.Tensor) -> torch.Tensor:
    """Bilinear terrain heights at (..., 2) world points, differentiable in xy (clamped at the edges)."""
    h = torch.as_tensor(hf.heights, dtype=xy.dtype)
    rows, cols = h.shape
    gx = ((xy[..., 0] - hf.origin[0]) / hf.cell).clamp(0, cols - 1)
    gy = ((xy[..., 1] - hf.origin[1]) / hf.cell).clamp(0, rows - 1)
    c0 = gx.detach().floor().long().clamp(max=max(cols - 2, 0))
    r0 = gy.detach().floor().long().clamp(max=max(rows - 2, 0))
    c1, r1 = (c0 + 1).clamp(max=cols - 1), (r0 + 1).clamp(max=rows - 1)
    fx, fy = gx - c0, gy - r0
    return (h[r0, c0] * (1 - fx) + h[r0, c1] * fx) * (1 - fy) + (h[r1, c0] * (1 - fx) + h[r1, c1] * fx) * fy


def load_value(path) -> TaskValue:
    from ..assets_check import verify_asset
    from ..errors import UNREADABLE, unreadable_asset
    verify_asset(path)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
        value = TaskValue(data["hidden"])
        value.load_state_dict(data["model"])
    except UNREADABLE as e:
        raise unreadable_asset("task value", path, e, "restore it (git checkout assets/pace) or make it with "
                               "train pace-value") from None
    value.eval()
    return value


class ValueGuidance:
    """TRACE's `value_fn`: V of every sampled plan, from the body at the plan's start, facing its first heading."""

    def __init__(self, path, heightfield: Optional[Heightfield] = None):
        self.value = load_value(path)
        for p in self.value.parameters():
            p.requires_grad_(False)
        self.heightfield = heightfield or Heightfield.flat()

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
        heights = _torch_heights(self.heightfield, pos[..., idx, :]) - ground
        return self.value(features(local, heights))


# ---------------------------------------------------------------- fitting to the tracker's returns


def trajectory_observation(tracker: Tracker) -> tuple[np.ndarray, np.ndarray]:
    """PACER's trajectory observation of every humanoid: its plan's next POINTS points (N, 10, 2) in its
    heading frame, and their terrain height above the ground under it (N, 10), from its current frame."""
    b = tracker.bank
    pos, quat = tracker.state()[:2]
    heading = heading_of_root(quat)
    t = tracker.frame / 30.0
    plan = b.plan_positions[tracker.clip]  # (N, T, 2), 10 Hz from the clip's start
    idx = np.minimum(np.round((t[:, None] + SPACING * np.arange(1, POINTS + 1)) * 10).astype(int), plan.shape[1] - 1)
    pts = plan[np.arange(len(idx))[:, None], idx]
    rel = pts - pos[:, None, :2]
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    local = np.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]], -1)
    hf = tracker.world.heightfield
    return local, hf.height_at(pts) - hf.height_at(pos[:, :2])[:, None]


def _env_features(env: TrackingEnv) -> np.ndarray:
    """Features of every env's plan from its current frame, in its body's heading frame."""
    local, heights = trajectory_observation(env)
    return features(torch.from_numpy(local), torch.from_numpy(heights)).numpy().astype(np.float32)


def collect(policy_path, steps: int, envs: int, terrain_tiles: int, seed: int):
    from .follow import load_tracker
    policy, meta = load_tracker(policy_path)
    from .train import assist_cap_scales
    env = TrackingEnv(EnvConfig(num_envs=envs, clips_per_body=4, terrain_tiles=terrain_tiles,
                                assist_cap_scales=assist_cap_scales(meta), seed=seed))
    env.assist = float(meta.get("run_assist", meta.get("assist", 0.0)))
    obs = env.reset()
    feats, rewards, ends = [], [], []
    for _ in range(steps):
        feats.append(_env_features(env))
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


def fit(feats, targets, epochs: int = 30, seed: int = 0) -> tuple[TaskValue, float]:
    torch.manual_seed(seed)
    value = TaskValue()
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
    p.add_argument("--steps", type=int, default=1500, help="control steps per env (30 Hz)")
    p.add_argument("--envs", type=int, default=64)
    p.add_argument("--terrain-tiles", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    start = time.time()
    feats, rewards, ends = collect(args.policy, args.steps, args.envs, args.terrain_tiles, args.seed)
    targets, valid = discounted(rewards, ends)
    x, y = feats[valid], targets[valid]
    if len(x) < MIN_SAMPLES:
        raise SystemExit(f"train pace-value: only {len(x)} returns with enough future seen; use --steps above "
                         f"{int(2 / (1 - GAMMA))} (a return needs that many steps after it)")
    value, held_mse = fit(x, y)
    baseline = float(np.mean((y - y.mean()) ** 2))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    info = {"samples": int(len(x)), "held_out_mse": held_mse, "constant_mse": baseline, "gamma": GAMMA,
            "minutes": round((time.time() - start) / 60, 1), "command": "train pace-value " + " ".join(argv or [])}
    torch.save({"model": value.state_dict(), "hidden": list(value.hidden), "info": json.dumps(info)}, out)
    from ..assets_check import update_checksums
    update_checksums(out.parent)  # a value written into assets/ passes verify_asset on load
    print(json.dumps(info))
    return 0
