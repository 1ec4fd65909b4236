"""The top speed physics plans may ask for: the tracker's own training speed.

The physics tracker learned to follow reference clips of at most `max_speed` (2.0 m/s, configs/
pace_tracker.json), but plans can be far faster: on the demo scene, TRACE's north walkers run 3.3-3.9 m/s
towards their 9 s goals (docs/results/system.md, "Speed cap"). So for physics every plan is retimed along
its own path (`retime`) so that it never asks for more than the cap: the path stays exactly the plan's,
only later; what is not covered by the next replan is simply planned again from where the body is.
`WithSpeedCap` does that to every plan of the replanning loop; `retime` alone serves whole plans (the
open loop). The scene and its scoring are unchanged; each plan records what it asked for
(`speed_cap_planned_top`) and how far the capped plan is behind it where the loop replans
(`speed_cap_behind`), and `cap_summary` words it.
"""
from __future__ import annotations

import dataclasses
import json
import math
from typing import Optional

import numpy as np

from .crowd_state import CrowdState, Plan
from .progress import Progress

MIN_CAP, MAX_CAP = 0.5, 10.0  # m/s: a cap outside this is a typo, not a choice (0 turns the cap off)
SLOWER = 1e-6  # metres: a frame this much behind the plan's arc counts as slowed


def trained_max_speed(meta: dict) -> float:
    """The top reference speed a tracker file was trained on: its recorded training config's `max_speed`,
    else the training default (2.0 m/s; files before the config was recorded used it)."""
    from .pace.train import TrainConfig
    recorded = json.loads(str(meta.get("train_config", "{}")) or "{}").get("max_speed")
    return float(recorded) if recorded else float(TrainConfig.max_speed)


def tracker_speed_cap(policy: Optional[str] = None) -> float:
    """The cap for the tracker at `policy` (None: the bundled one): its trained top speed."""
    from .pace.follow import load_controller
    return trained_max_speed(load_controller(policy)[1])


def check_cap(cap: float) -> float:
    """`cap` as a float; ValueError naming `speed_cap` where it is neither 0 (off) nor MIN_CAP-MAX_CAP."""
    cap = float(cap)
    if not (cap == 0.0 or MIN_CAP <= cap <= MAX_CAP):
        raise ValueError(f"speed_cap: {cap:g} m/s is outside {MIN_CAP:g}-{MAX_CAP:g} m/s (0 = no cap)")
    return cap


def retime(positions: np.ndarray, headings: np.ndarray, start: np.ndarray, start_heading: np.ndarray,
           dt: float, cap: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Plans (N, T, 2) / (N, T) from `start` (N, 2) / (N,) slowed along their own paths so that no step
    is faster than `cap` m/s: the arc walked by frame k is min(the plan's, the capped one's at k - 1 plus
    cap dt), so a plan that slows again catches up, and one never faster than `cap` is returned as it is.
    Returns positions, headings, speeds (N, T) and the arc each frame is behind the plan (N, T) metres."""
    positions, headings = np.asarray(positions, np.float64), np.asarray(headings, np.float64)
    n, t = headings.shape
    path = np.concatenate([np.asarray(start, np.float64).reshape(n, 1, 2), positions], 1)  # (N, T + 1, 2)
    heads = np.unwrap(np.concatenate([np.asarray(start_heading, np.float64).reshape(n, 1), headings], 1), axis=1)
    arc = np.concatenate([np.zeros((n, 1)), np.cumsum(np.linalg.norm(np.diff(path, axis=1), axis=-1), 1)], 1)
    step = cap * dt
    k = np.arange(t + 1)
    # s'_k = min(s_k, s'_(k-1) + step) unrolled: min over j <= k of s_j + (k - j) step
    capped = np.minimum(arc, k * step + np.minimum.accumulate(arc - k * step, axis=1))
    out_pos, out_head = path.copy(), heads.copy()
    for i in range(n):
        slowed = np.flatnonzero(capped[i] < arc[i] - SLOWER)
        if not len(slowed):
            continue
        # the segment of the plan's path each slowed frame now lies on (it moves: s_(j-1) < s' <= s_j)
        j = np.clip(np.searchsorted(arc[i], capped[i, slowed], side="left"), 1, t)
        u = ((capped[i, slowed] - arc[i, j - 1]) / np.maximum(arc[i, j] - arc[i, j - 1], 1e-12))[:, None]
        out_pos[i, slowed] = path[i, j - 1] + u * (path[i, j] - path[i, j - 1])
        out_head[i, slowed] = heads[i, j - 1] + u[:, 0] * (heads[i, j] - heads[i, j - 1])
    speeds = np.linalg.norm(np.diff(out_pos, axis=1), axis=-1) / dt
    wrapped = np.remainder(out_head[:, 1:] + math.pi, 2 * math.pi) - math.pi
    behind = np.where(capped < arc - SLOWER, arc - capped, 0.0)  # exactly 0 where the plan is kept
    return out_pos[:, 1:], wrapped, speeds, behind[:, 1:]


def step_speeds(positions: np.ndarray, start: np.ndarray, dt: float) -> np.ndarray:
    """(N, T) speeds of plans (N, T, 2) that start at `start` (N, 2)."""
    path = np.concatenate([np.asarray(start, np.float64)[:, None], np.asarray(positions, np.float64)], 1)
    return np.linalg.norm(np.diff(path, axis=1), axis=-1) / dt


def capped_paths(positions: np.ndarray, headings: np.ndarray, dt: float, cap: float) -> tuple[np.ndarray, np.ndarray, dict]:
    """Whole paths (N, T, 2) / (N, T) whose frame 0 is the start (a CrowdResult's plan, the open loop)
    retimed to `cap`, with the extras a capped run records (one "plan": the whole path)."""
    pos, head, _, behind = retime(positions[:, 1:], headings[:, 1:], positions[:, 0], headings[:, 0], dt, cap)
    asked = step_speeds(positions[:, 1:], positions[:, 0], dt)
    extras = {"speed_cap": np.float32(cap), "speed_cap_planned_top": asked.max(1, initial=0.0)[None].astype(np.float32),
              "speed_cap_behind": (behind[:, -1] if behind.shape[1] else np.zeros(len(pos)))[None].astype(np.float32)}
    return (np.concatenate([positions[:, :1], pos], 1).astype(positions.dtype),
            np.concatenate([headings[:, :1], head], 1).astype(headings.dtype), extras)


class WithSpeedCap:
    """A planner whose plans never ask for more than `cap` m/s (see `retime`); `replan_every` is the loop's,
    so that each plan records how far behind it the capped plan is where the loop replans."""

    def __init__(self, planner, cap: float, replan_every: float):
        self.planner, self.cap, self.replan_every = planner, float(cap), replan_every
        self.name = planner.name

    def plan(self, state: CrowdState, progress: Optional[Progress] = None) -> Plan:
        from .loop import followed_steps
        plan = self.planner.plan(state, progress)
        start, start_heading = state.positions[:, -1], state.headings[:, -1]
        pos, head, speeds, behind = retime(plan.positions, plan.headings, start, start_heading, plan.dt, self.cap)
        total = int(round(state.scene.duration / state.dt))
        keep = followed_steps(plan.steps, total - state.steps, max(1, int(round(self.replan_every / state.dt))))
        asked = step_speeds(plan.positions, start, plan.dt)[:, :keep]
        extras = {**plan.extras, "speed_cap_planned_top": asked.max(1, initial=0.0).astype(np.float32),
                  "speed_cap_behind": behind[:, keep - 1].astype(np.float32)}
        return dataclasses.replace(plan, positions=pos, headings=head, speeds=speeds, extras=extras)


def cap_summary(extras: dict, agent_ids) -> Optional[str]:
    """One line for the CLI and Blender: the cap, how many agents' plans it slowed, by how much; None
    where the run had no cap."""
    cap = float(extras.get("speed_cap", 0.0))
    if cap <= 0.0:
        return None
    asked = np.asarray(extras.get("speed_cap_planned_top", np.zeros((0, len(agent_ids)))), np.float64)
    behind = np.asarray(extras.get("speed_cap_behind", np.zeros_like(asked)), np.float64)
    slowed = (asked > cap + 1e-3).any(0) if asked.size else np.zeros(len(agent_ids), bool)
    if not slowed.any():
        return f"speed cap {cap:.2f} m/s (the tracker's training speed): no plan asked for more"
    return (f"speed cap {cap:.2f} m/s (the tracker's training speed): slowed the plans of {int(slowed.sum())} of "
            f"{len(agent_ids)} agents ({', '.join(a for a, s in zip(agent_ids, slowed) if s)}), which asked up to "
            f"{asked.max():.2f} m/s; at most {behind.max():.2f} m behind their plan where it was replanned")
