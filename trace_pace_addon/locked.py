"""Re-plan some agents while the others keep the paths they have (iteration on a shot: edit one agent's
waypoint, re-plan that agent only).

    result = replan(scene, earlier_result, only=["hero"], planner="trace", motion="kinematic")

The agents not in `only` are *locked*: their executed paths (and motion, where the earlier result has it)
are copied from the earlier result bit for bit, and the re-planned agents see them as moving obstacles
along those paths, exactly where they will be:
- the replanning loop runs as usual with `LockedPlanner` around the planner: every plan's rows of the
  locked agents are replaced by their given paths, so the executed history (the next plan's neighbours)
  holds them where they are;
- ORCA (`orca.OrcaPlanner.locked`): in the simulator the locked agents are driven along their paths
  (placed on the path every substep, velocity along it, no reaction to others), so the free agents' ORCA
  constraints see their true velocities;
- TRACE (`trace.planner.TracePlanner.locked`): every guidance loss and the sample choice see the locked
  agents' rows of each sample replaced by their given future (`pin_trace`), so agent avoidance pushes the
  re-planned agents away from where the locked ones really walk.
Motion: only the re-planned agents are animated; the locked agents' motion rows are the earlier ones.
Physics is refused: the simulated bodies of all agents interact, so one cannot be re-run alone.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from .crowd_state import PLAN_DT, CrowdState, Plan
from .errors import PipelineError
from .progress import Progress, ensure
from .result import CrowdResult
from .scene import CrowdScene

START_TOLERANCE = 1e-3  # metres: a locked agent's path must start where the scene puts the agent


class LockError(PipelineError):
    """The earlier result or the agent list does not fit the scene; the message names what."""


@dataclass
class LockedPaths:
    """Which agents keep a given path, and that path at PLAN_DT from t = 0 (scene order)."""
    locked: np.ndarray  # (N,) bool
    positions: np.ndarray  # (N, F, 2); rows of free agents are unused
    headings: np.ndarray  # (N, F)

    @classmethod
    def from_result(cls, scene: CrowdScene, result: CrowdResult, only: Sequence[str]) -> "LockedPaths":
        """Everyone but the agents `only` keeps its executed path from `result` (a result of this scene)."""
        ids = scene.agent_ids
        if list(result.agent_ids) != ids:
            raise LockError("the earlier result's agents are not the scene's (agents were added, removed or "
                            "renamed since): plan everyone again")
        if abs(result.plan_dt - PLAN_DT) > 1e-9:
            raise LockError(f"the earlier result is planned at {result.plan_dt} s steps, not {PLAN_DT} s")
        frames = int(round(scene.duration / PLAN_DT)) + 1
        if result.plan_positions.shape[1] != frames:
            raise LockError(f"the earlier result lasts {(result.plan_positions.shape[1] - 1) * PLAN_DT:.1f} s, the "
                            f"scene {scene.duration:.1f} s: plan everyone again for the new duration")
        unknown = [a for a in only if a not in ids]
        if unknown:
            raise LockError(f"agent(s) to re-plan not in the scene: {', '.join(unknown)}")
        if not only:
            raise LockError("no agent to re-plan: name at least one")
        locked = np.array([a not in set(only) for a in ids])
        positions = np.asarray(result.plan_positions, dtype=np.float64)
        moved = [ids[i] for i in np.flatnonzero(locked)
                 if np.linalg.norm(positions[i, 0] - np.asarray(scene.agents[i].position)) > START_TOLERANCE]
        if moved:
            raise LockError(f"agent(s) {', '.join(moved)} start elsewhere than in the earlier result: re-plan "
                            "them too")
        return cls(locked=locked, positions=positions, headings=np.asarray(result.plan_headings, dtype=np.float64))

    def future(self, after: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """Frames after+1 .. after+steps of every path (N, steps, 2), (N, steps); past the path's end the agent
        stands on its last frame."""
        idx = np.minimum(np.arange(after + 1, after + steps + 1), self.positions.shape[1] - 1)
        return self.positions[:, idx], self.headings[:, idx]

    def at_time(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) positions on the paths at time t (linear between frames) and (N, 2) velocities there."""
        last = self.positions.shape[1] - 1
        k = min(int(np.floor(t / PLAN_DT + 1e-9)), last)
        nxt = min(k + 1, last)
        u = min(max(t / PLAN_DT - k, 0.0), 1.0)
        a, b = self.positions[:, k], self.positions[:, nxt]
        return a + u * (b - a), (b - a) / PLAN_DT

    def steer_orca(self, sim, time: float, sub_dt: float) -> None:
        """Before an RVO2 step at `time`: put every locked agent on its path, moving along it, deaf to the others
        (no neighbours), so the free agents' constraints use where the locked ones really go."""
        pos, _ = self.at_time(time)
        nxt, _ = self.at_time(time + sub_dt)
        for i in np.flatnonzero(self.locked):
            v = tuple(map(float, (nxt[i] - pos[i]) / sub_dt))
            sim.setAgentMaxNeighbors(int(i), 0)
            sim.setAgentMaxSpeed(int(i), max(float(np.hypot(*v)) * 1.01, 1e-3))
            sim.setAgentPosition(int(i), tuple(map(float, pos[i])))
            sim.setAgentVelocity(int(i), v)
            sim.setAgentPrefVelocity(int(i), v)

    def pin_trace(self, state: CrowdState, horizon: int, objectives: list, finalise=None):
        """TRACE's guidance objectives and sample hook with the locked agents' rows of every sample replaced by
        their given future, so losses, gradients and the sample choice see them where they will walk."""
        import torch

        from .trace import guidance as G

        pos, head = self.future(state.steps, horizon)
        prev = np.concatenate([state.positions[:, -1:], pos], 1)
        speed = np.linalg.norm(np.diff(prev, axis=1), axis=-1) / state.dt
        mask = torch.tensor(self.locked)

        def pin(p: G.Plans) -> G.Plans:
            t = lambda a: torch.as_tensor(a, dtype=p.positions.dtype)[:, None].expand(-1, p.positions.shape[1], *a.shape[1:])
            keep = mask[:, None, None]
            return G.Plans(positions=torch.where(keep[..., None], t(pos), p.positions),
                           headings=torch.where(keep, t(head), p.headings),
                           speeds=torch.where(keep, t(speed), p.speeds), start=p.start, dt=p.dt)

        pinned = [dataclasses.replace(o, loss=lambda p, f=o.loss: f(pin(p))) for o in objectives]
        return pinned, (lambda p: pin(finalise(p) if finalise is not None else p))


class LockedPlanner:
    """A loop planner whose plans keep the locked agents on their given paths (the planner itself should see
    them too: see `replan`)."""

    def __init__(self, inner, locked: LockedPaths):
        self.inner, self.locked, self.name = inner, locked, inner.name

    def plan(self, state: CrowdState, progress: Optional[Progress] = None) -> Plan:
        plan = self.inner.plan(state, progress)
        pos, head = self.locked.future(state.steps, plan.steps)
        m = self.locked.locked
        positions, headings = np.array(plan.positions, dtype=np.float64), np.array(plan.headings, dtype=np.float64)
        positions[m], headings[m] = pos[m], head[m]
        speeds = None
        if plan.speeds is not None:
            prev = np.concatenate([state.positions[:, -1:], pos], 1)
            speeds = np.array(plan.speeds, dtype=np.float64)
            speeds[m] = (np.linalg.norm(np.diff(prev, axis=1), axis=-1) / state.dt)[m]
        return dataclasses.replace(plan, positions=positions, headings=headings, speeds=speeds)


def replan(scene: CrowdScene, earlier: CrowdResult, only: Sequence[str], planner: str = "orca",
           motion: str = "none", progress: Optional[Progress] = None,
           planner_options: Optional[dict] = None) -> CrowdResult:
    """Re-plan (and, with motion "kinematic", re-animate) the agents `only`; everyone else keeps its path and
    motion from `earlier`, a result of this scene, and is avoided there (see the module docstring)."""
    from .loop import run
    from .pipeline import make_planner, with_value_guidance
    from .plan_follower import PlanFollower

    progress = ensure(progress)
    if motion not in ("none", "kinematic"):
        raise PipelineError(f"re-planning some agents works with kinematic motion or none, not {motion!r} "
                            "(physics simulates every body together: animate everyone)")
    options = with_value_guidance(scene, planner, motion, planner_options)  # refused here when asked for
    locked = LockedPaths.from_result(scene, earlier, only)
    inner = make_planner(planner, options or None)
    inner.locked = locked
    plan_share = 0.6 if motion == "kinematic" else 1.0
    result = run(scene, LockedPlanner(inner, locked), PlanFollower(), progress=progress.sub(0.0, plan_share))
    m = locked.locked
    # bit for bit the earlier paths (the loop carried them as float64; the result stores float32)
    result.plan_positions[m] = earlier.plan_positions[m]
    result.plan_headings[m] = earlier.plan_headings[m]
    result.extras["locked_agents"] = m.copy()
    if motion == "kinematic":
        result.motion = _animate_free(scene, result, earlier, m, progress.sub(plan_share, 1.0, "kinematic motion: "))
    result.validate()
    progress.report(1.0, "re-planned " + ", ".join(a for a, lock in zip(scene.agent_ids, m) if not lock))
    return result


def _animate_free(scene: CrowdScene, result: CrowdResult, earlier: CrowdResult, locked: np.ndarray,
                  progress: Progress) -> dict:
    """Kinematic motion of the free agents, merged with the locked agents' earlier motion (all of it new
    when the earlier result has none, or at another frame rate or length)."""
    from .motion.body import BodyShape
    from .motion.kinematic import animate
    from .terrain import Heightfield

    heightfield = Heightfield.from_terrain(scene.terrain) if scene.terrain is not None else None
    old = earlier.motion
    frames = int(round((result.plan_positions.shape[1] - 1) * result.plan_dt * scene.fps)) + 1
    reuse = bool(old) and float(old["fps"]) == float(scene.fps) and old["root_positions"].shape[1] == frames
    todo = ~locked if reuse else np.ones_like(locked)
    shapes = [BodyShape.from_height_gender(a.body.height, a.body.gender) for a in scene.agents]
    new = animate(result.plan_positions[todo], result.plan_headings[todo], result.plan_dt,
                  [s for s, t in zip(shapes, todo) if t], height_at=heightfield.height_at if heightfield else None,
                  fps=scene.fps, seed=scene.seed, progress=progress)
    if not reuse:
        return new
    merged = {}
    for key, value in old.items():
        arr = np.asarray(value)
        if key in new and arr.ndim and arr.shape[0] == len(locked):
            arr = arr.copy()
            arr[todo] = new[key]
        merged[key] = arr
    return merged
