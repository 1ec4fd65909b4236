"""What has happened so far in a crowd run (the executed history, reached waypoints and events per agent),
and the two records that pass through the replanning loop: a planner's `Plan` and a follower's `Segment`.

Planners read the state (`plan(state) -> Plan`), followers read it and return what they executed
(`follow(plan, state, seconds) -> Segment`), and the loop (`loop.py`) folds each segment into the state with
`advance`. Plain numpy, so that it sits below every planner and follower (ORCA never loads torch).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from .scene import CrowdScene

PLAN_DT = 0.1  # the planning rate (10 Hz) of every executed history
REACHED = 0.5  # metres: a waypoint counts as reached once the executed path came this close
EARLY = 0.5  # seconds: a timed waypoint counts as reached no earlier than this before its time


@dataclass
class AgentEvent:
    """Something a follower reports about one agent, e.g. kind "fall" (a physics follower) at a time and place."""
    agent: int  # index into scene.agents
    kind: str
    time: float  # seconds from the start of the run
    position: tuple[float, float]


@dataclass
class Plan:
    """Where a planner wants every agent to go: `steps` frames at `dt` after the state's time."""
    positions: np.ndarray  # (N, T, 2) world metres; frame k at state.time + (k + 1) dt
    headings: np.ndarray  # (N, T) radians
    dt: float = PLAN_DT
    speeds: Optional[np.ndarray] = None  # (N, T) m/s where the planner knows them (else from the positions)
    extras: dict = field(default_factory=dict)  # arrays to keep per plan (the loop stacks them over plans)
    planner_state: Any = None  # becomes the state's planner_state for the next plan

    @property
    def steps(self) -> int:
        return self.positions.shape[1]


@dataclass
class Segment:
    """What a follower executed: K frames at the plan rate after the state's time (t + dt ... t + seconds)."""
    positions: np.ndarray  # (N, K, 2) world metres
    headings: np.ndarray  # (N, K) radians
    speeds: np.ndarray  # (N, K) m/s along the path at each frame
    # full-body frames at the scene's fps for the same seconds (the first segment also has the frame at
    # t = 0): result.MOTION_FRAME_KEYS are (N, F, ...) and concatenated over segments, other keys are constant
    motion: dict = field(default_factory=dict)
    events: list[AgentEvent] = field(default_factory=list)
    follower_state: Any = None  # whatever the follower needs to continue from here; replaces the state's


@dataclass
class CrowdState:
    """The executed history of every agent of `scene` at PLAN_DT from t = 0 (frame 0) to now (the last frame)."""
    scene: CrowdScene
    positions: np.ndarray  # (N, F, 2)
    headings: np.ndarray  # (N, F)
    speeds: np.ndarray  # (N,) current speed
    reached: list[list[float]]  # per agent, the time each of its waypoints was reached, in order
    events: list[AgentEvent] = field(default_factory=list)  # in the order the follower reported them
    dt: float = PLAN_DT
    planner_state: Any = None  # owned by the planner (caches, random generators that span replans)
    follower_state: Any = None  # owned by the follower (e.g. the simulator's state)

    @classmethod
    def start(cls, scene: CrowdScene, dt: float = PLAN_DT) -> "CrowdState":
        """Everyone where the scene puts them at t = 0; the current speed is the last step of an agent's
        past where it has one, else its preferred speed (the scene places agents walking)."""
        speeds = np.array([np.linalg.norm(np.subtract(a.past[-1], a.past[-2])) / dt
                           if a.past is not None and len(a.past) >= 2 else a.speed for a in scene.agents],
                          dtype=np.float64)
        n = len(scene.agents)
        return cls(scene=scene, positions=scene.positions().reshape(n, 1, 2).astype(np.float64),
                   headings=scene.headings().reshape(n, 1).astype(np.float64), speeds=speeds,
                   reached=[[] for _ in range(n)], dt=dt)

    @property
    def steps(self) -> int:
        """Frames executed after t = 0."""
        return self.positions.shape[1] - 1

    @property
    def time(self) -> float:
        return self.steps * self.dt

    def next_waypoints(self) -> list[int]:
        """Per agent, the index of its first unreached waypoint (= len(waypoints) once all are reached)."""
        return [len(r) for r in self.reached]

    def advance(self, segment: Segment) -> None:
        """Append an executed segment: history, current speed, waypoints it reached, its events."""
        n, k = segment.positions.shape[:2]
        if n != len(self.scene.agents) or segment.headings.shape != (n, k) or segment.speeds.shape != (n, k):
            raise ValueError(f"segment: expected ({len(self.scene.agents)}, K) frames, got positions "
                             f"{segment.positions.shape}, headings {segment.headings.shape}, speeds {segment.speeds.shape}")
        times = self.time + self.dt * np.arange(1, k + 1)
        self._mark_reached(segment.positions, times)
        self.positions = np.concatenate([self.positions, segment.positions], 1)
        self.headings = np.concatenate([self.headings, segment.headings], 1)
        self.speeds = segment.speeds[:, -1]
        self.events.extend(segment.events)
        self.follower_state = segment.follower_state

    def _mark_reached(self, positions: np.ndarray, times: np.ndarray) -> None:
        # Waypoints are taken in order; each one counts if a frame of the segment came within REACHED (the
        # rule the TRACE planner always used), reached at the first such frame; the next one can be reached
        # from that frame on (not before it), so reached times never go back. A timed waypoint counts only
        # from EARLY before its time: an agent there early waits for it (a stand-and-wait waypoint).
        for i, agent in enumerate(self.scene.agents):
            first = 0
            while len(self.reached[i]) < len(agent.waypoints):
                w = agent.waypoints[len(self.reached[i])]
                close = np.linalg.norm(positions[i] - np.asarray(w.position), axis=-1) <= REACHED
                if w.time is not None:
                    close &= times >= w.time - EARLY - 1e-9
                within = np.flatnonzero(close[first:])
                if not len(within):
                    break
                first += int(within[0])
                self.reached[i].append(float(times[first]))

    def closest_approaches(self) -> list[list[float]]:
        """Per agent, for each of its waypoints, the executed path's closest distance to it from the frame
        the last reached waypoint before it was reached (frame 0 when none was) to now."""
        out = []
        for i, agent in enumerate(self.scene.agents):
            dists = []
            for k, w in enumerate(agent.waypoints):
                before = min(k, len(self.reached[i]))  # reached waypoints before this one
                first = int(round(self.reached[i][before - 1] / self.dt)) if before else 0
                dists.append(float(np.linalg.norm(self.positions[i, first:] - np.asarray(w.position), axis=-1).min()))
            out.append(dists)
        return out

    def step_velocities(self) -> np.ndarray:
        """(N, 2) velocity over the last executed frame (zero at t = 0)."""
        if self.steps == 0:
            return np.zeros((len(self.scene.agents), 2))
        return (self.positions[:, -1] - self.positions[:, -2]) / self.dt
