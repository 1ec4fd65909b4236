"""The clearance planners keep between simulated bodies.

A scene's agents are discs (`Body.radius`, 0.3 m by default), and planners keep those discs apart. The
physics humanoids are wider than that once they walk: with their arm swing, capsule bodies touched with
more than 50 N wherever plans passed 0.6-0.8 m apart (10th / 50th / 90th percentile of the pelvis distance
at a hit 0.58 / 0.63 / 0.82 m, docs/results/pacer.md), and with plans 0.9 m apart their strides still
reach into each other's (pelvises 0.9-1.3 m apart at a hit); with plans 1.0 m apart a leading foot still
meets the trailing ankle or knee of the body walking 1 m in front (pelvises 0.97-1.04 m apart,
docs/results/system.md). So for physics the planners see every disc widened to `PHYSICS_CLEARANCE`
(`with_clearance`); the scene itself, its collision counts included, is unchanged.
"""
from __future__ import annotations

import copy
from dataclasses import replace
from typing import Optional

import numpy as np

from .crowd_state import CrowdState, Plan
from .progress import Progress
from .scene import CrowdScene

# ORCA plans followed by the physics tracker (eval pacer, 30 agents): fail in terrain / obstacles / crowd
# 0.47 / 0.60 / 0.97 with 0.3 m discs, 0.23 / 0.17 / 0.22 with 0.45 m and 0.23 / 0.10 / 0.07 with 0.5 m
# (2 scenes); the demo over seeds 0-9: 21 failed bodies of 100 with 0.45 m, 11 with 0.5 m (system.md). With
# the 41.74 M tracker, closed loop (eval system, 3 scenes), ORCA / TRACE with the product's guidance fail
# 0.06 / 0.02, 0.07 / 0.12, 0.11 / 0.12 with 0.5 m and 0.04 / 0.04, 0.02 / 0.09, 0.00 / 0.02 with 0.55 m
# (0.6 m: the crowd 0.00 / 0.06); the demo 10 failed bodies of 100 with 0.5 m, 4 with 0.55 m
PHYSICS_CLEARANCE = 0.55


def widened(scene: CrowdScene, clearance: float) -> CrowdScene:
    """`scene` with every agent's disc at least `clearance`, but never more than its start's distance to
    the nearest obstacle (a start the scene allows stays a start the planners can leave)."""
    radii = scene.radii()
    room = np.full(len(radii), np.inf)
    if scene.obstacles:
        import shapely
        from shapely.ops import unary_union
        blocked = unary_union([shapely.Polygon(o.polygon) for o in scene.obstacles])
        room = shapely.distance(blocked, shapely.points(scene.positions()))
    wide = np.maximum(radii, np.minimum(clearance, room))
    agents = [replace(a, body=replace(a.body, radius=float(r))) for a, r in zip(scene.agents, wide)]
    return replace(scene, agents=agents)


class WithClearance:
    """A planner that plans as if every disc were `clearance` wide (see `widened`); the state it is
    given, and so the executed history and the waypoints reached, are the loop's own."""

    def __init__(self, planner, scene: CrowdScene, clearance: float):
        self.planner = planner
        self.name = planner.name
        self.scene = widened(scene, clearance)

    def plan(self, state: CrowdState, progress: Optional[Progress] = None) -> Plan:
        view = copy.copy(state)  # shallow: the planner reads the state; only its scene differs
        view.scene = self.scene
        return self.planner.plan(view, progress)

