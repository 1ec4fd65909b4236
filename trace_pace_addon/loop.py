"""The replanning loop: plan, follow part of the plan, replan from what was executed, until the scene ends.

    state = CrowdState.start(scene)                       # t = 0: the scene's positions and headings
    while state.time < scene.duration:
        plan = planner.plan(state)                        # where everyone should go next
        seconds = the rest of the scene if the plan reaches the scene's end, else min(replan_every, plan)
        segment = follower.follow(plan, state, seconds)   # what was executed
        state.advance(segment)                            # history, reached waypoints, events, follower_state

The contract (data types in `crowd_state`):

Planner: `name` (str, the CrowdResult's planner) and `plan(state, progress=None) -> Plan`. A plan holds
  positions (N, T, 2) and headings (N, T) at `Plan.dt` = state.dt (10 Hz), frame k at state.time + (k + 1) dt;
  optionally speeds (N, T); `extras`, arrays per plan that the loop stacks over plans into the result's
  extras (a plan without a key counts as zeros there); and `planner_state`, what the planner must carry
  to its next plan (a random generator spanning replans), which the loop puts in state.planner_state.
  `orca.OrcaPlanner`, `trace.planner.TracePlanner`.

Follower: `progress_share` (float, the part of each plan-and-follow step's progress its work takes) and
  `follow(plan, state, seconds, progress=None) -> Segment`. It must not change the state; it returns
  - positions (N, K, 2), headings (N, K) and speeds (N, K) of the executed root path at the plan rate,
    K = round(seconds / plan.dt), frames at state.time + k dt for k = 1..K (a follower simulating at a
    higher rate downsamples its own path to these instants);
  - optionally `motion`: full-body frames at scene.fps at state.time + j / fps for j = 1..seconds * fps
    (and j = 0 in the first segment, state.time == 0), the `result.MOTION_FRAME_KEYS` as (N, F, ...) arrays
    that the loop concatenates over segments, the other motion keys (fps, joint names, body shapes)
    the same in every segment; every segment has motion or none has;
  - `events` (crowd_state.AgentEvent: agent, kind such as "fall", time, position), kept in state.events;
  - `follower_state`: what it needs to continue from here (a simulator's state), put in
    state.follower_state for its next call.
  `plan_follower.PlanFollower` executes the plan itself (the open loop).

Waypoints count as reached where the executed path comes within crowd_state.REACHED, so every planner
sees the same progress through an agent's waypoints (`state.next_waypoints()`), whatever executed it.

`run` puts into the CrowdResult (see result.py): the executed path as `plan_positions` / `plan_headings`;
what the plans asked for over the same instants as `planned_positions` / `planned_headings` (each plan's
frames that its follower was given; equal to the executed path for PlanFollower); every plan in full as
`plans`; each waypoint's reached time and closest approach as `waypoints`; the followers' events as `events`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Protocol

import numpy as np

from .crowd_state import CrowdState, Plan, Segment
from .progress import Progress, ensure
from .result import MOTION_FRAME_KEYS, CrowdResult, Events, Plans, Waypoints
from .scene import CrowdScene


class Planner(Protocol):
    name: str

    def plan(self, state: CrowdState, progress: Optional[Progress] = None) -> Plan: ...


class Follower(Protocol):
    progress_share: float

    def follow(self, plan: Plan, state: CrowdState, seconds: float, progress: Optional[Progress] = None) -> Segment: ...


@dataclass
class Execution:
    """A finished run: the final state, every plan's extras stacked (plans, ...), the joined motion, what
    the plans asked for over the executed instants (N, T, 2) / (N, T) (frame 0 the start), and every plan."""
    state: CrowdState
    plan_extras: dict
    motion: dict
    planned_positions: Optional[np.ndarray] = None
    planned_headings: Optional[np.ndarray] = None
    plans: Optional[Plans] = None


def execute(scene: CrowdScene, planner: Planner, follower: Follower, replan_every: float = 2.0,
            progress: Optional[Progress] = None) -> Execution:
    progress = ensure(progress)
    state = CrowdState.start(scene)
    total = int(round(scene.duration / state.dt))
    every = max(1, int(round(replan_every / state.dt)))
    extras, motions = [], []
    planned = [(state.positions, state.headings)]  # frame 0, then each plan's followed frames
    starts, plan_positions, plan_headings = [], [], []
    while state.steps < total:
        left = total - state.steps
        # this step's share of the run's progress, split between planning and following
        lo, hi = state.steps / total, (state.steps + min(every, left)) / total
        mid = hi - (hi - lo) * follower.progress_share
        # every message says which plan and stage it comes from ("TRACE plan 2, 2.0 s: denoising step 3/10")
        stage = f"plan {len(starts) + 1}, {state.time:.1f} s: "
        plan = planner.plan(state, progress.sub(lo, mid, f"{planner.name.upper()} {stage}"))
        if abs(plan.dt - state.dt) > 1e-9:
            raise ValueError(f"planner {planner.name}: plans at {plan.dt} s steps, the loop runs at {state.dt} s")
        keep = followed_steps(plan.steps, left, every)
        starts.append(state.time)
        plan_positions.append(np.asarray(plan.positions))
        plan_headings.append(np.asarray(plan.headings))
        planned.append((plan_positions[-1][:, :keep], plan_headings[-1][:, :keep]))
        segment = follower.follow(plan, state, keep * state.dt, progress.sub(mid, hi, f"following {stage}"))
        if segment.positions.shape[1] != keep:
            raise ValueError(f"follower: asked for {keep} frames, executed {segment.positions.shape[1]}")
        state.advance(segment)
        state.planner_state = plan.planner_state
        extras.append(plan.extras)
        motions.append(segment.motion)
        progress.report(state.steps / total, f"{planner.name}: {state.time:.1f} / {scene.duration:.1f} s executed")
    return Execution(state=state, plan_extras=_stack(extras), motion=_join(motions),
                     planned_positions=np.concatenate([p for p, _ in planned], 1),
                     planned_headings=np.concatenate([h for _, h in planned], 1),
                     plans=Plans.stack(starts, plan_positions, plan_headings))


def followed_steps(plan_steps: int, left: int, every: int) -> int:
    """How many frames of a plan the loop follows, with `left` steps of the scene to go: all of them to the
    scene's end where the plan reaches it (the TRACE planner always did), else `every` (or the plan's all)."""
    return left if plan_steps >= left else min(every, plan_steps)


def run(scene: CrowdScene, planner: Planner, follower: Follower, replan_every: float = 2.0,
        progress: Optional[Progress] = None) -> CrowdResult:
    """The executed paths (and motion, where the follower gives it) of every agent from t = 0 to the
    scene's duration at 10 Hz, with the planned paths, every plan, waypoints reached and events, as a
    CrowdResult (see the module docstring)."""
    done = execute(scene, planner, follower, replan_every, progress)
    state = done.state
    return CrowdResult(agent_ids=scene.agent_ids, plan_dt=state.dt, plan_positions=state.positions,
                       plan_headings=state.headings, planner=planner.name, seed=scene.seed,
                       motion=done.motion, extras=done.plan_extras, planned_positions=done.planned_positions,
                       planned_headings=done.planned_headings, waypoints=waypoint_record(state),
                       events=Events.from_list(state.events), plans=done.plans)


def waypoint_record(state: CrowdState) -> Waypoints:
    """Every agent's waypoints with the state's reached times (NaN = not yet) and closest approaches."""
    rows = []
    closest = state.closest_approaches()
    for i, agent in enumerate(state.scene.agents):
        for k, w in enumerate(agent.waypoints):
            rows.append((i, w.position, np.nan if w.time is None else w.time,
                         state.reached[i][k] if k < len(state.reached[i]) else np.nan, closest[i][k]))
    return Waypoints(agent=[r[0] for r in rows], positions=np.array([r[1] for r in rows], float).reshape(-1, 2),
                     target_times=[r[2] for r in rows], reached_times=[r[3] for r in rows],
                     closest=[r[4] for r in rows])


def _stack(per_plan: list[dict]) -> dict:
    out = {}
    for key in sorted({k for e in per_plan for k in e}):
        like = next(e[key] for e in per_plan if key in e)
        out[key] = np.stack([e[key] if key in e else np.zeros_like(like) for e in per_plan])
    return out


def _join(per_segment: list[dict]) -> dict:
    if not any(per_segment):
        return {}
    if not all(per_segment):
        raise ValueError("follower: motion in some segments only")
    joined = dict(per_segment[-1])
    for key in MOTION_FRAME_KEYS:
        if key in joined:
            joined[key] = np.concatenate([m[key] for m in per_segment], 1)
    return joined
