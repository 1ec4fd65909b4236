"""Scores of one planned authored scene (issue 12): waypoints, collisions, clearance, group spread, arrival.

Everything is read from the executed paths (`CrowdResult.plan_positions`, (N, T, 2) at `dt`, frame 0 = t 0)
and the scene, so ORCA and TRACE are scored the same way:
- final waypoint reached: the path's closest approach to it within FINAL_RADIUS, or SHARED_RADIUS where
  another agent's final waypoint lies within SHARED_SPOT of it (they cannot both stand on it);
- intermediate waypoint passed: closest approach within PASS_RADIUS, searched in order (from the frame
  the previous waypoint was passed, or its closest approach when it was missed);
- timed waypoint on time: within PASS_RADIUS at the frame of its time;
- agent collision: a pair of agents whose centres come closer than COLLISION_DISTANCE at some frame;
- obstacle clearance: the smallest gap between an agent's disc and an obstacle polygon (negative = inside);
- group spread: per group the largest pairwise distance at each frame, its SPREAD_PERCENTILE over frames;
- time to arrive: the first frame within the final waypoint's radius;
- top speed: the fastest step of any agent (a check that no planner edit makes agents jump);
- end distance: the mean distance of each agent's last position to its final waypoint (the demo's old
  measure, docs/results/trace_scenes.md).
numpy only (`result_summary.polygon_distance` for obstacles).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from trace_pace_addon.result_summary import polygon_distance
from trace_pace_addon.scene import CrowdScene

FINAL_RADIUS = 0.5
SHARED_RADIUS = 1.0
SHARED_SPOT = 1.0  # metres between two agents' final waypoints that make it one shared spot
PASS_RADIUS = 0.5
COLLISION_DISTANCE = 0.5
SPREAD_PERCENTILE = 90


@dataclass
class SceneScores:
    finals: int  # final waypoints reached
    finals_total: int
    intermediate: int  # intermediate waypoints passed
    intermediate_total: int
    timed: int  # timed waypoints on time
    timed_total: int
    collisions: int  # agent pairs
    clearance: float  # metres (inf without obstacles)
    obstacle_hits: int  # agents whose disc entered an obstacle
    group_spread: float  # metres, the worst group (nan without groups)
    arrive_mean: float  # seconds, over the agents that arrived
    arrive_max: float
    top_speed: float  # m/s
    end_mean: float = float("nan")  # metres from the last position to the final waypoint, mean over agents
    wall: float = float("nan")  # seconds to plan

    @property
    def waypoints(self) -> int:
        return self.finals + self.intermediate

    @property
    def waypoints_total(self) -> int:
        return self.finals_total + self.intermediate_total


def final_radii(scene: CrowdScene) -> np.ndarray:
    """(N,) the radius within which each agent's final waypoint counts (nan without waypoints)."""
    finals = np.array([a.waypoints[-1].position if a.waypoints else (np.nan, np.nan) for a in scene.agents], float)
    d = np.linalg.norm(finals[:, None] - finals[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    shared = (d < SHARED_SPOT).any(axis=1)
    out = np.where(shared, SHARED_RADIUS, FINAL_RADIUS)
    return np.where(np.isnan(finals[:, 0]), np.nan, out)


def waypoint_scores(scene: CrowdScene, positions: np.ndarray, dt: float) -> dict:
    """Finals reached, intermediates passed, timed on time, and each arriving agent's arrival time."""
    radii = final_radii(scene)
    out = dict(finals=0, finals_total=0, intermediate=0, intermediate_total=0, timed=0, timed_total=0, arrivals=[])
    for i, a in enumerate(scene.agents):
        first = 0
        for k, w in enumerate(a.waypoints):
            d = np.linalg.norm(positions[i] - np.asarray(w.position), axis=-1)
            if w.time is not None:
                out["timed_total"] += 1
                frame = min(int(round(w.time / dt)), len(d) - 1)
                out["timed"] += int(d[frame] < PASS_RADIUS)
            if k == len(a.waypoints) - 1:
                out["finals_total"] += 1
                within = np.flatnonzero(d[first:] < radii[i])
                if len(within):
                    out["finals"] += 1
                    out["arrivals"].append((first + within[0]) * dt)
                continue
            out["intermediate_total"] += 1
            within = np.flatnonzero(d[first:] < PASS_RADIUS)
            if len(within):
                out["intermediate"] += 1
                first += int(within[0])
            else:
                first += int(d[first:].argmin())
    return out


def collision_pairs(positions: np.ndarray, distance: float = COLLISION_DISTANCE) -> int:
    """Agent pairs whose centres come closer than `distance` at some frame."""
    n = len(positions)
    pairs = 0
    for i in range(n):
        d = np.linalg.norm(positions[i + 1:] - positions[i], axis=-1)  # (n - i - 1, T)
        pairs += int((d < distance).any(axis=1).sum())
    return pairs


def obstacle_clearance(scene: CrowdScene, positions: np.ndarray) -> tuple[float, int]:
    """The smallest disc-to-obstacle gap over every agent and frame, and the agents whose disc went in
    (a gap below -1 cm, the tolerance for touching)."""
    if not scene.obstacles:
        return float("inf"), 0
    centre = np.min([polygon_distance(positions, o.polygon) for o in scene.obstacles], axis=0)  # (N, T)
    gap = centre - scene.radii()[:, None]
    return float(gap.min()), int((gap.min(axis=1) < -0.01).sum())


def group_spread(scene: CrowdScene, positions: np.ndarray) -> float:
    """The worst group's SPREAD_PERCENTILE (over frames) of its largest pairwise distance; nan without groups."""
    index = {a.id: i for i, a in enumerate(scene.agents)}
    spreads = []
    for members in scene.groups:
        p = positions[[index[m] for m in members]]  # (M, T, 2)
        largest = np.linalg.norm(p[:, None] - p[None], axis=-1).max(axis=(0, 1))  # (T,)
        spreads.append(float(np.percentile(largest, SPREAD_PERCENTILE)))
    return max(spreads) if spreads else float("nan")


def end_distance(scene: CrowdScene, positions: np.ndarray) -> float:
    """Mean over agents with waypoints of the distance from the last position to the final waypoint."""
    ends = [np.linalg.norm(positions[i, -1] - np.asarray(a.waypoints[-1].position))
            for i, a in enumerate(scene.agents) if a.waypoints]
    return float(np.mean(ends)) if ends else float("nan")


def score(scene: CrowdScene, positions: np.ndarray, dt: float, wall: Optional[float] = None) -> SceneScores:
    w = waypoint_scores(scene, positions, dt)
    clearance, hits = obstacle_clearance(scene, positions)
    arrivals = np.array(w.pop("arrivals"), float)
    return SceneScores(**w, collisions=collision_pairs(positions), clearance=clearance, obstacle_hits=hits,
                       group_spread=group_spread(scene, positions),
                       arrive_mean=float(arrivals.mean()) if len(arrivals) else float("nan"),
                       arrive_max=float(arrivals.max()) if len(arrivals) else float("nan"),
                       top_speed=float(np.linalg.norm(np.diff(positions, axis=1), axis=-1).max(initial=0.0) / dt),
                       end_mean=end_distance(scene, positions),
                       wall=float("nan") if wall is None else wall)
