"""ORCA (RVO2) baseline planner for a CrowdScene: the rule-based reference every learned result is compared to.

Agents steer toward their waypoints in order at their preferred speed (or at the speed that makes them
arrive on time at a timed waypoint), stop at the last one, and walk straight ahead when they have none.
Simulated at 60 Hz like the ORCA data generator, returned at the planner's 10 Hz.

ORCA alone only avoids collisions locally and stalls in front of a wall, so with obstacles the agents
follow a roadmap (as in RVO2's own Roadmap example): nodes at the corners of the obstacles grown by the
largest agent radius plus a margin, edges where RVO2 reports visibility; every 0.1 s each agent heads
for the visible node (or the goal itself) that minimises the remaining path length.

Obstacles are RVO2 polygon obstacles (counter-clockwise). A walkable area is given to RVO2 as its
boundary: each walkable polygon's outline clockwise (RVO2's "negative" obstacle that keeps agents inside)
and its holes counter-clockwise, so agents stay on the walkable area without building its complement.

As a planner of the replanning loop (`OrcaPlanner`) it simulates from the state's present: agents start
where the executed history ends, with its last velocity, heading for their first unreached waypoint.
"""
from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np

from .crowd_state import PLAN_DT, CrowdState, Plan
from .progress import Progress, ensure
from .scene import CrowdScene

SIM_HZ = 60
ARRIVE_RADIUS = 0.4  # advance to the next waypoint inside this distance
STOP_RADIUS = 0.05  # at the last waypoint, stand still inside this distance
STOPPED_SPEED = 0.05  # below this speed the heading is held, not taken from the velocity
NEIGHBOR_DIST, MAX_NEIGHBORS, TIME_HORIZON, TIME_HORIZON_OBST = 15.0, 10, 3.5, 3.5  # generator means
MIN_MAX_SPEED = 2.0  # the generator's max speed; raised for agents asked to walk faster
ROADMAP_MARGIN = 0.2  # roadmap nodes sit this far beyond an agent's radius from obstacles
# Up to ROADMAP_DENSE_NODES roadmap nodes every pair is tested for visibility (quadratic, exact visibility
# graph); above it each node is linked only to its ROADMAP_NEIGHBOURS nearest nodes (a KD-tree), goals to
# their ROADMAP_NEIGHBOURS nearest, and shortest paths are one Dijkstra per goal: n log n, not n^2.
ROADMAP_DENSE_NODES = 200
ROADMAP_NEIGHBOURS = 16
ROADMAP_TRIES = 64  # visible-node candidates tried per query in the sparse roadmap
# RVO2 builds its obstacle tree in time cubic in one polygon's vertices (a 1000-vertex ring takes 45 s), so a
# polygon of more than SIMPLE_POLYGON_VERTICES vertices is given to RVO2 and the roadmap simplified: for an
# obstacle an outer approximation (grown by `tol`, simplified by `tol`: it contains the obstacle, and lies
# within 2 `tol` of it), for a walkable area an inner one; `tol` starts at SIMPLIFY_TOLERANCE and doubles
# until the vertex count fits. Polygons within the count are used exactly as given.
SIMPLE_POLYGON_VERTICES = 64
SIMPLIFY_TOLERANCE = 0.02  # metres


def simplified(points, outward: bool = True) -> list:
    """The polygon's rings for RVO2: [exterior] as given when it has at most SIMPLE_POLYGON_VERTICES
    vertices, else the exterior rings of a simplified outer (obstacle) or inner (walkable) approximation."""
    pts = [(float(x), float(y)) for x, y in points]
    if len(pts) <= SIMPLE_POLYGON_VERTICES:
        return [pts]
    from shapely.geometry import Polygon

    poly = Polygon(pts)
    tol = SIMPLIFY_TOLERANCE
    while True:
        approx = poly.buffer(tol if outward else -tol, join_style="mitre").simplify(tol, preserve_topology=True)
        parts = [g for g in getattr(approx, "geoms", [approx]) if not g.is_empty]
        rings = [list(g.exterior.coords[:-1]) for g in parts]
        if sum(len(r) for r in rings) <= SIMPLE_POLYGON_VERTICES or tol >= 0.5:
            return rings
        tol *= 2


def ccw(points) -> list[tuple[float, float]]:
    """The polygon's vertices in counter-clockwise order (RVO2 obstacles must be)."""
    pts = [(float(x), float(y)) for x, y in points]
    area2 = sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(pts, pts[1:] + pts[:1]))
    return pts if area2 > 0 else pts[::-1]


def add_obstacles(sim, obstacles: Sequence, walkable: Sequence = ()) -> None:
    """Add obstacle polygons (any orientation) and walkable-area boundaries to an RVO2 simulator."""
    for poly in obstacles:
        for ring in simplified(poly, outward=True):
            sim.addObstacle(ccw(ring))
    if walkable:
        from shapely.geometry import Polygon
        from shapely.ops import unary_union

        free = unary_union([Polygon(p) for p in walkable])
        for part in getattr(free, "geoms", [free]):
            for ring in simplified(part.exterior.coords[:-1], outward=False):
                sim.addObstacle(ccw(ring)[::-1])  # clockwise: agents stay inside
            for hole in part.interiors:
                for ring in simplified(hole.coords[:-1], outward=True):
                    sim.addObstacle(ccw(ring))
    sim.processObstacles()


def headings_from_velocities(vel: np.ndarray, initial: np.ndarray, min_speed: float = STOPPED_SPEED) -> np.ndarray:
    """atan2 of (N, T, 2) velocities; where speed < min_speed the previous heading is held."""
    n, t = vel.shape[:2]
    out = np.empty((n, t), dtype=np.float64)
    last = np.asarray(initial, dtype=np.float64).copy()
    speed = np.linalg.norm(vel, axis=-1)
    ang = np.arctan2(vel[..., 1], vel[..., 0])
    for k in range(t):
        moving = speed[:, k] >= min_speed
        last = np.where(moving, ang[:, k], last)
        out[:, k] = last
    return out


class _Roadmap:
    """Shortest paths around obstacles through visibility-graph nodes (all-pairs distances precomputed)."""

    def __init__(self, sim, obstacles: Sequence, walkable: Sequence, radius: float):
        from scipy.sparse.csgraph import shortest_path
        from shapely.geometry import Polygon
        from shapely.ops import unary_union

        self.sim, self.radius = sim, radius
        clearance = radius + ROADMAP_MARGIN
        rings = []
        if obstacles:
            grown = unary_union([Polygon(ring).buffer(clearance, join_style="mitre")
                                 for o in obstacles for ring in simplified(o, outward=True)])
            for part in getattr(grown, "geoms", [grown]):
                rings += [part.exterior] + list(part.interiors)
        if walkable:
            free = unary_union([Polygon(w) for w in walkable]).buffer(-clearance, join_style="mitre")
            for part in getattr(free, "geoms", [free]):
                rings += [part.exterior] + list(part.interiors)
        nodes = [pt for ring in rings for pt in ring.coords[:-1]]
        self.nodes = np.array(nodes, dtype=np.float64).reshape(-1, 2)
        n = len(self.nodes)
        self._to_goal: dict = {}
        self.sparse = n > ROADMAP_DENSE_NODES
        if self.sparse:
            self._build_sparse()
            return
        graph = np.zeros((n, n))
        for i in range(n):
            for j in range(i + 1, n):
                if self._visible(self.nodes[i], self.nodes[j]):
                    graph[i, j] = graph[j, i] = max(float(np.hypot(*(self.nodes[i] - self.nodes[j]))), 1e-9)
        self.between = shortest_path(graph, method="D", directed=False) if n else graph

    def _build_sparse(self) -> None:
        from scipy.sparse import coo_matrix
        from scipy.spatial import cKDTree

        n = len(self.nodes)
        self.tree = cKDTree(self.nodes)
        k = min(ROADMAP_NEIGHBOURS + 1, n)
        _, near = self.tree.query(self.nodes, k=k)
        pairs = {(min(i, int(j)), max(i, int(j))) for i in range(n) for j in np.atleast_1d(near[i]) if int(j) != i}
        rows, cols, lengths = [], [], []
        for i, j in sorted(pairs):
            if self._visible(self.nodes[i], self.nodes[j]):
                d = max(float(np.hypot(*(self.nodes[i] - self.nodes[j]))), 1e-9)
                rows += [i, j]
                cols += [j, i]
                lengths += [d, d]
        self.edges = (np.array(rows, dtype=np.int64), np.array(cols, dtype=np.int64), np.array(lengths))
        self._coo = coo_matrix

    def _visible(self, p, q) -> bool:
        return bool(self.sim.queryVisibility(tuple(map(float, p)), tuple(map(float, q)), self.radius * 0.95))

    def _node_costs(self, goal: tuple) -> np.ndarray:
        """Per node, the shortest path length to `goal` (inf where unreachable)."""
        if goal not in self._to_goal:
            if self.sparse:
                self._to_goal[goal] = self._sparse_costs(goal)
            else:
                direct = np.array([np.hypot(*(nd - goal)) if self._visible(nd, goal) else np.inf
                                   for nd in self.nodes])
                self._to_goal[goal] = (self.between + direct[None]).min(axis=1) if len(direct) else direct
        return self._to_goal[goal]

    def _sparse_costs(self, goal: tuple) -> np.ndarray:
        from scipy.sparse.csgraph import dijkstra

        n = len(self.nodes)
        _, near = self.tree.query(goal, k=min(ROADMAP_NEIGHBOURS, n))
        rows, cols, lengths = (list(a) for a in self.edges)
        for j in np.atleast_1d(near):
            j = int(j)
            if self._visible(self.nodes[j], goal):
                d = max(float(np.hypot(*(self.nodes[j] - goal))), 1e-9)
                rows += [n, j]
                cols += [j, n]
                lengths += [d, d]
        graph = self._coo((lengths, (rows, cols)), shape=(n + 1, n + 1)).tocsr()
        return dijkstra(graph, directed=False, indices=n)[:n]

    def next_target(self, pos: np.ndarray, goal) -> np.ndarray:
        """Where to head now on the way to `goal`: the goal if it is visible, else the best visible node."""
        goal = (float(goal[0]), float(goal[1]))
        if not len(self.nodes) or self._visible(pos, goal):
            return np.asarray(goal)
        costs = self._node_costs(goal)
        best, best_cost = None, np.inf
        for tries, k in enumerate(np.argsort(costs + np.hypot(*(self.nodes - pos).T))):
            if not np.isfinite(costs[k]) or (self.sparse and tries >= ROADMAP_TRIES):
                break
            if self._visible(pos, self.nodes[k]):
                best, best_cost = k, costs[k]
                break
        return self.nodes[best] if best is not None and np.isfinite(best_cost) else np.asarray(goal)

    def path(self, pos: np.ndarray, goal, legs: int = 32) -> np.ndarray:
        """(K, 2) the corners of the route from `pos` to `goal`, the goal last: the roadmap nodes it passes
        while the goal is hidden (the learned planner's subgoals around obstacles)."""
        goal = (float(goal[0]), float(goal[1]))
        here, corners = np.asarray(pos, dtype=np.float64), []
        for _ in range(legs):
            if not len(self.nodes) or self._visible(here, goal):
                break
            costs = self._node_costs(goal)
            away = np.hypot(*(self.nodes - here).T)
            order = np.argsort(np.where(away > 1e-6, costs + away, np.inf))[:ROADMAP_TRIES]
            step = next((k for k in order if np.isfinite(costs[k]) and away[k] > 1e-6
                         and self._visible(here, self.nodes[k])), None)
            if step is None:
                break
            here = self.nodes[step]
            corners.append(here)
        return np.array(corners + [np.asarray(goal)])


class _Steering:
    """Per-agent waypoint following: which waypoint is active and the preferred velocity toward it."""

    def __init__(self, scene: CrowdScene, max_speeds: np.ndarray, roadmap: Optional[_Roadmap], active: list[int]):
        self.agents = scene.agents
        self.max_speeds = max_speeds
        self.roadmap = roadmap
        self.active = list(active)
        self.heading_for = [None] * len(scene.agents)  # roadmap target, refreshed every planner frame

    def refresh_targets(self, positions: np.ndarray) -> None:
        for i, agent in enumerate(self.agents):
            if agent.waypoints and self.roadmap is not None:
                self._advance(i, positions[i])
                self.heading_for[i] = self.roadmap.next_target(positions[i], agent.waypoints[self.active[i]].position)

    def _advance(self, i: int, pos: np.ndarray) -> int:
        wps = self.agents[i].waypoints
        k = self.active[i]
        while k < len(wps) - 1 and np.hypot(*(np.asarray(wps[k].position) - pos)) < ARRIVE_RADIUS:
            k += 1
            self.heading_for[i] = None
        self.active[i] = k
        return k

    def preferred_velocity(self, i: int, pos: np.ndarray, now: float) -> tuple[float, float]:
        agent = self.agents[i]
        wps = agent.waypoints
        if not wps:
            return (agent.speed * math.cos(agent.heading), agent.speed * math.sin(agent.heading))
        k = self._advance(i, pos)
        goal = np.asarray(wps[k].position, dtype=np.float64)
        dist = float(np.hypot(*(goal - pos)))
        target = goal if self.heading_for[i] is None else np.asarray(self.heading_for[i])
        delta = target - pos
        step = float(np.hypot(*delta))
        speed = self._speed(i, pos, now, k)
        if k == len(wps) - 1:
            if dist < STOP_RADIUS:
                return (0.0, 0.0)
            speed = min(speed, dist / 0.5)  # ease into the final stop instead of oscillating around it
        if step < 1e-9:
            return (0.0, 0.0)
        return (float(delta[0] / step * speed), float(delta[1] / step * speed))

    def _speed(self, i: int, pos: np.ndarray, now: float, k: int) -> float:
        """Preferred speed, or path length to the next timed waypoint over the time left (capped)."""
        agent = self.agents[i]
        wps = agent.waypoints
        timed = next((j for j in range(k, len(wps)) if wps[j].time is not None), None)
        if timed is None:
            return agent.speed
        path = np.vstack([pos] + [np.asarray(w.position) for w in wps[k:timed + 1]])
        length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
        left = wps[timed].time - now
        if left <= 1e-6:
            return float(self.max_speeds[i])  # late: hurry
        return float(min(length / left, self.max_speeds[i]))


class OrcaPlanner:
    """ORCA from the state's present to the end of the scene, or for `horizon` seconds when given (so that
    the loop replans it, e.g. from a physics follower's state)."""
    name = "orca"
    locked = None  # locked.LockedPaths: agents the simulator drives along given paths (the others avoid them)

    def __init__(self, horizon: Optional[float] = None):
        self.horizon = horizon

    def plan(self, state: CrowdState, progress: Optional[Progress] = None) -> Plan:
        import rvo2

        progress = ensure(progress)
        scene = state.scene
        left = int(round(scene.duration / PLAN_DT)) - state.steps
        steps = left if self.horizon is None else min(left, int(round(self.horizon / PLAN_DT)))
        substeps = int(round(PLAN_DT * SIM_HZ))
        sim = rvo2.PyRVOSimulator(1.0 / SIM_HZ, NEIGHBOR_DIST, MAX_NEIGHBORS, TIME_HORIZON, TIME_HORIZON_OBST,
                                  0.3, MIN_MAX_SPEED)
        max_speeds = np.array([max(MIN_MAX_SPEED, 1.5 * a.speed) for a in scene.agents])
        current = state.positions[:, -1].copy()
        for a, vmax, p, v in zip(scene.agents, max_speeds, current, state.step_velocities()):
            sim.addAgent(tuple(map(float, p)), NEIGHBOR_DIST, MAX_NEIGHBORS, TIME_HORIZON,
                         TIME_HORIZON_OBST, float(a.body.radius), float(vmax), tuple(map(float, v)))
        add_obstacles(sim, [o.polygon for o in scene.obstacles], scene.walkable)

        roadmap = None
        if scene.obstacles or scene.walkable:
            roadmap = _Roadmap(sim, [o.polygon for o in scene.obstacles], scene.walkable, float(scene.radii().max()))
        # the state's first unreached waypoint; past the last one, the last one (ORCA stands on it)
        active = [min(k, max(len(a.waypoints) - 1, 0)) for k, a in zip(state.next_waypoints(), scene.agents)]
        steering = _Steering(scene, max_speeds, roadmap, active)
        n = len(scene.agents)
        pos = np.zeros((n, steps, 2))
        vel = np.zeros((n, steps, 2))
        for f in range(steps):
            steering.refresh_targets(current)
            for s in range(substeps):
                now = state.time + (f * substeps + s) / SIM_HZ
                for i in range(n):
                    sim.setAgentPrefVelocity(i, steering.preferred_velocity(i, current[i], now))
                if self.locked is not None:
                    self.locked.steer_orca(sim, now, 1.0 / SIM_HZ)
                sim.doStep()
                current = np.array([sim.getAgentPosition(i) for i in range(n)])
            pos[:, f] = current
            vel[:, f] = [sim.getAgentVelocity(i) for i in range(n)]
            if (f + 1) % 10 == 0 or f == steps - 1:
                progress.report((f + 1) / steps, f"ORCA {state.time + (f + 1) * PLAN_DT:.1f} / {scene.duration:.1f} s")
        return Plan(positions=pos, headings=headings_from_velocities(vel, state.headings[:, -1]), dt=PLAN_DT,
                    speeds=np.linalg.norm(vel, axis=-1))


def plan_orca(scene: CrowdScene, progress: Optional[Progress] = None) -> tuple[np.ndarray, np.ndarray]:
    """Plan every agent with ORCA in one go. Returns positions (N, T, 2) and headings (N, T) at 10 Hz, T
    includes t = 0."""
    state = CrowdState.start(scene)
    plan = OrcaPlanner().plan(state, progress)
    return np.concatenate([state.positions, plan.positions], 1), np.concatenate([state.headings, plan.headings], 1)
