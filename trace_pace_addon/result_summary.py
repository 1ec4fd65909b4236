"""Per agent outcome of a run, from a CrowdResult and its scene: waypoints reached (with times), closest
approach to the missed ones, collisions with agents and obstacles along the executed paths, falls.

Collisions are read from the executed path (`result.plan_positions`) at the plan rate, the way metrics.py
counts them: two agents collide while their centres are closer than the sum of their radii; an agent hits
an obstacle while its centre is closer to the obstacle's polygon than its radius (or inside it). One
collision is one run of consecutive frames in contact (with one partner or one obstacle). Falls and lost
paths come from the result's events (a physics follower reports them). numpy only.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .result import CrowdResult


@dataclass
class Contact:
    """One collision: a run of frames from `start` to `end` (seconds) in contact with `other`."""
    other: str  # the other agent's id, or "obstacle <index>"
    start: float
    end: float


@dataclass
class AgentOutcome:
    agent_id: str
    waypoints: int  # how many the scene gave it
    reached_times: list[float]  # of the reached ones, in order
    missed: list[tuple[int, tuple[float, float], float]]  # (waypoint index, position, closest approach m)
    agent_contacts: list[Contact] = field(default_factory=list)
    obstacle_contacts: list[Contact] = field(default_factory=list)
    falls: list[tuple[float, tuple[float, float]]] = field(default_factory=list)  # (time, position)
    lost: list[float] = field(default_factory=list)  # times it lost its path
    recorded: bool = True  # False: the result has no waypoint record (a version-1 file)

    @property
    def reached(self) -> int:
        return len(self.reached_times)


def _runs(flags: np.ndarray, dt: float) -> list[tuple[float, float]]:
    """(start, end) times of the runs of True in a (T,) frame mask (frame k at k dt)."""
    edges = np.diff(np.concatenate([[0], flags.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    return [(float(s * dt), float(e * dt)) for s, e in zip(starts, ends)]


def polygon_distance(points: np.ndarray, polygon) -> np.ndarray:
    """Distance (m) from (..., 2) points to a closed polygon's area: 0 inside, else to its nearest edge."""
    pts = np.asarray(points, dtype=np.float64)
    poly = np.asarray(polygon, dtype=np.float64)
    a, b = poly, np.roll(poly, -1, axis=0)  # edges a -> b
    ab = b - a
    rel = pts[..., None, :] - a  # (..., E, 2)
    t = np.clip(np.sum(rel * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    edge = np.linalg.norm(rel - t[..., None] * ab, axis=-1).min(-1)
    # inside: even-odd ray casting along +x
    x, y = pts[..., 0, None], pts[..., 1, None]
    crosses = ((a[:, 1] > y) != (b[:, 1] > y)) & (
        x < a[:, 0] + (y - a[:, 1]) * ab[:, 0] / np.where(ab[:, 1] == 0, 1e-12, ab[:, 1]))
    inside = np.sum(crosses, -1) % 2 == 1
    return np.where(inside, 0.0, edge)


def agent_contacts(positions: np.ndarray, radii, dt: float, ids: list[str]) -> list[list[Contact]]:
    """Per agent, its collisions with other agents along (N, T, 2) paths (centres closer than r_i + r_j)."""
    p = np.asarray(positions, dtype=np.float64)
    n = p.shape[0]
    r = np.broadcast_to(np.asarray(radii, dtype=np.float64), (n,))
    out = [[] for _ in range(n)]
    for i in range(n):
        for j in range(i + 1, n):
            close = np.linalg.norm(p[i] - p[j], axis=-1) < r[i] + r[j]
            for start, end in _runs(close, dt):
                out[i].append(Contact(ids[j], start, end))
                out[j].append(Contact(ids[i], start, end))
    for contacts in out:
        contacts.sort(key=lambda c: (c.start, c.other))
    return out


def obstacle_contacts(positions: np.ndarray, radii, dt: float, obstacles) -> list[list[Contact]]:
    """Per agent, its collisions with obstacle polygons (`obstacles`: lists of (x, y) vertices)."""
    p = np.asarray(positions, dtype=np.float64)
    n = p.shape[0]
    r = np.broadcast_to(np.asarray(radii, dtype=np.float64), (n,))
    out = [[] for _ in range(n)]
    for k, polygon in enumerate(obstacles):
        d = polygon_distance(p, polygon)  # (N, T)
        for i in range(n):
            for start, end in _runs(d[i] < r[i], dt):
                out[i].append(Contact(f"obstacle {k}", start, end))
    for contacts in out:
        contacts.sort(key=lambda c: (c.start, c.other))
    return out


def agent_outcomes(result: CrowdResult, scene) -> list[AgentOutcome]:
    """Every agent's outcome; `scene` (the CrowdScene the result was made from) gives radii and obstacles."""
    ids = result.agent_ids
    if list(scene.agent_ids) != list(ids):
        raise ValueError("result and scene have different agents")
    pos, dt = result.plan_positions, result.plan_dt
    with_agents = agent_contacts(pos, scene.radii(), dt, ids)
    with_obstacles = obstacle_contacts(pos, scene.radii(), dt, [o.polygon for o in scene.obstacles])
    w, ev = result.waypoints, result.events
    out = []
    for i, agent_id in enumerate(ids):
        count = len(scene.agents[i].waypoints)
        reached, missed = [], []
        if w is not None:
            for k, row in enumerate(w.of(i)):
                if np.isfinite(w.reached_times[row]):
                    reached.append(float(w.reached_times[row]))
                else:
                    missed.append((k, tuple(float(v) for v in w.positions[row]), float(w.closest[row])))
        falls, lost = [], []
        if ev is not None:
            falls = [(float(ev.time[j]), tuple(float(v) for v in ev.position[j])) for j in ev.of(i, "fell")]
            lost = [float(ev.time[j]) for j in ev.of(i, "lost")]
        out.append(AgentOutcome(agent_id=agent_id, waypoints=count, reached_times=reached, missed=missed,
                                agent_contacts=with_agents[i], obstacle_contacts=with_obstacles[i],
                                falls=falls, lost=lost, recorded=w is not None))
    return out


def _contacts_text(contacts: list[Contact], what: str) -> str:
    if not contacts:
        return f"0 with {what}"
    first = ", ".join(f"{c.other} at {c.start:.1f} s" for c in contacts[:3]) + (", ..." if len(contacts) > 3 else "")
    return f"{len(contacts)} with {what} ({first})"


def agent_line(o: AgentOutcome, target_times: Optional[list[float]] = None) -> str:
    """One agent's outcome in one line."""
    if not o.recorded:
        wp = "waypoints not recorded"
    elif not o.waypoints:
        wp = "no waypoints"
    else:
        times = []
        for k, t in enumerate(o.reached_times):
            due = target_times[k] if target_times is not None and k < len(target_times) else None
            times.append(f"#{k + 1} {t:.1f} s" + (f" (due {due:.1f} s)" if due is not None and np.isfinite(due) else ""))
        wp = f"reached {o.reached} of {o.waypoints} waypoints" + (f" ({', '.join(times)})" if times else "")
        if o.missed:
            wp += "; missed " + ", ".join(f"#{k + 1} ({x:.1f}, {y:.1f}) by {d:.2f} m" for k, (x, y), d in o.missed)
    parts = [wp, "collisions " + _contacts_text(o.agent_contacts, "agents") + ", "
             + _contacts_text(o.obstacle_contacts, "obstacles")]
    parts.append("fell at " + ", ".join(f"{t:.1f} s" for t, _ in o.falls) if o.falls else "no falls")
    if o.lost:
        parts.append("lost its path at " + ", ".join(f"{t:.1f} s" for t in o.lost))
    return f"{o.agent_id}: " + "; ".join(parts)


def summary_lines(result: CrowdResult, scene) -> list[str]:
    """A crowd line, then one line per agent (what `plan` and `animate` print)."""
    outcomes = agent_outcomes(result, scene)
    total = sum(o.waypoints for o in outcomes)
    head = "outcome (executed paths): "
    if result.waypoints is None:
        head += "waypoints not recorded"
    else:
        head += f"{sum(o.reached for o in outcomes)} of {total} waypoints reached"
    head += (f"; {sum(bool(o.agent_contacts) for o in outcomes)} of {len(outcomes)} agents collided with an agent"
             f", {sum(bool(o.obstacle_contacts) for o in outcomes)} with an obstacle")
    if result.events is not None:
        head += f"; {sum(bool(o.falls) for o in outcomes)} fell"
    lines = [head]
    for i, o in enumerate(outcomes):
        due = None
        if result.waypoints is not None:
            due = [float(result.waypoints.target_times[r]) for r in result.waypoints.of(i)]
        lines.append("  " + agent_line(o, due))
    return lines
