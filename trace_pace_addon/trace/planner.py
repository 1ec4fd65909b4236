"""TRACE as a CrowdScene planner for the replanning loop: `TracePlanner(...).plan(state) -> Plan`.

Every agent is planned jointly (all agents x samples in one batch), one 5.2 s horizon from the state's
present; the loop (`loop.py`) executes 2 s of it and replans from the executed state, whose motion
becomes the new history (before t = 0 the history is the scene's `past`, or walking at the preferred
speed). Waypoints: an agent's first unreached one (`CrowdState.next_waypoints`) is its target (timed
and within the horizon: the at-time loss; untimed and within reach: the any-time
loss; otherwise the global-waypoint progress loss, plus, a change from the reference, the any-time loss
on the point one horizon along the straight line to it, which keeps far-goal progress from drifting
sideways: on the demo scene it halved the mean distance of plan ends to the last waypoints, 4.1 -> 2.3 m).

Stopping at the last waypoint (an artist expects an agent to stop where its path ends, as the ORCA planner
does). Two parts:
- guidance: while an agent heads for its final waypoint within the horizon it keeps the any-time / at-time
  loss and also gets a low-speed objective after arrival (`guidance.speed_after_arrival`: its speed at the
  steps after the plan first comes within REACHED of the waypoint, that indicator detached so it never holds
  a plan back); once the final waypoint is reached, the stay loss (`guidance.waypoint_stay`: distance to the
  waypoint plus a speed term at every step), so its samples, which the other agents avoid, stand there;
- a hard stop: guidance is soft (with the bundled weights and 10 steps the chosen plans hover 0.5-0.8 m from
  a waypoint), so once a plan comes within HOLD_RADIUS of the final waypoint it is replaced from there by a
  stop on the waypoint (`hold_at_final_waypoint`: a cubic from its velocity there to rest on the waypoint
  with constant deceleration along the line to it, so no overshoot; heading frozen) and the agent stands
  still. A plan that passes within PASS_RADIUS and walks away stops at its closest approach instead (the
  waypoint is often taken by an agent already standing there). The stop is applied to every sample
  before the samples are scored and chosen (`FinalStops`), so the choice, and the other agents' avoidance
  in it, sees where agents will really stand. Holding at the closest approach within 0.3 m (tried first)
  left most agents never held, as their plans rarely come that close.

Sample choice: with agent avoidance or groups on, the planner's default is the joint choice
(`joint_selection`; the reference's one index per scene is `selection="scene"`). On the demo scene and
a 20-agent crossing (`bench/trace_scene_quality.py`, docs/results/trace_scenes.md, 3 seeds) it took the
mean distance of plan ends to the last waypoints from 1.35 to 0.43 m (demo) and 1.83 to 0.39 m (crossing),
and agent collisions from 0.4-0.6 to 0.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from .. import maps
from ..crowd_state import REACHED, CrowdState, Plan
from ..data.features import MODEL_NEIGHBOURS, history_features, neighbour_features
from ..progress import Progress
from ..scene import CrowdScene
from . import guidance as G
from .config import TraceConfig
from .diffusion import Normaliser, Schedule
from .model import TraceModel
from .sampler import Context, SamplerOptions, sample
from .weights import weights_for

ASSETS = Path(__file__).resolve().parents[2] / "assets" / "trace"
DEFAULT_WEIGHTS_FILE = ASSETS / "trace.pt"
HOLD_RADIUS = 1.0  # metres: within this of its final waypoint a plan settles onto it and stops
PASS_RADIUS = 3.0  # metres: a plan passing its final waypoint this close and walking away stops at its closest approach
PASS_AWAY = 0.5  # metres it must draw away after the closest approach to count as passing
SETTLE_SPEED = 0.4  # m/s: a slower (or standing) agent settles onto its final waypoint as if at this speed
MOVING = 0.02  # metres per frame: slower frames keep the previous heading
DEFAULTS = {"samples": 20, "steps": 10, "guidance_weight_cfg": 0.0, "guidance_mode": "clean", "through_denoiser": True,
            "selection": "joint"}
OPTION_KEYS = set(DEFAULTS) | {"weights", "value_fn"}


# ---------------------------------------------------------------- weights


def load_model(weights: Optional[str | Path] = None) -> tuple[TraceModel, TraceConfig]:
    path = Path(weights) if weights else DEFAULT_WEIGHTS_FILE
    if not path.is_file():
        raise FileNotFoundError(
            f"TRACE weights not found: {path} (train them with `python -m trace_pace_addon train trace "
            f"--config configs/trace_orca.json --export assets/trace`, or pass --weights FILE)")
    config = path.with_name("config.json")
    if not config.is_file():
        raise FileNotFoundError(f"TRACE config not found: {config} (it sits beside the weights file)")
    return _load(str(path.resolve()), path.stat().st_mtime)


@functools.lru_cache(maxsize=2)
def _load(path: str, mtime: float) -> tuple[TraceModel, TraceConfig]:
    from ..pipeline import UNREADABLE, unreadable_asset
    try:
        cfg = TraceConfig.from_json(Path(path).with_name("config.json"))
        model = TraceModel(cfg.model, Normaliser.from_lists(cfg.norm_add, cfg.norm_div))
        state = torch.load(path, weights_only=True)
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
    except UNREADABLE as e:
        raise unreadable_asset("TRACE weights (or the config.json beside them)", path, e,
                               "restore them (git checkout assets/trace) or pass --weights FILE") from None
    return model.eval(), cfg


# ---------------------------------------------------------------- histories -> model inputs


def window_speeds(points: np.ndarray, dt: float) -> np.ndarray:
    """(K, F) speeds along histories (K, F, 2): backward differences, the window's first frame forward.
    Training's `samples.frame_speeds` differs at a window's first frame (it looks back past the window) and
    at the first frame of a partial `past` (here 0: the padding repeats it); kept as the bundled weights
    have always been planned with it."""
    step = np.linalg.norm(np.diff(points, axis=1), axis=-1) / dt
    return np.concatenate([step[:, :1], step], 1)


@dataclass
class Tracks:
    """Executed world positions/headings of every agent at 10 Hz, with availability (oldest first)."""
    points: np.ndarray  # (N, F, 2)
    headings: np.ndarray  # (N, F)
    available: np.ndarray  # (N, F) bool
    speed: np.ndarray  # (N,) current speed

    @classmethod
    def of(cls, state: CrowdState, frames: int) -> "Tracks":
        """The state's executed frames after t = 0, preceded by `frames` frames up to t = 0: an agent's
        past, else walking along its heading at its preferred speed."""
        scene, dt = state.scene, state.dt
        n = len(scene.agents)
        pts, hd = np.zeros((n, frames, 2)), np.zeros((n, frames))
        av = np.zeros((n, frames), dtype=bool)
        for i, a in enumerate(scene.agents):
            if a.past is not None and len(a.past) >= 2:
                past = np.asarray(a.past[-frames:], dtype=np.float64)
                k = len(past)
                pts[i, -k:], av[i, -k:] = past, True
                pts[i, :-k] = past[0]
                hd[i] = _headings_along(pts[i], a.heading)
            else:  # constant velocity along the heading at the preferred speed
                back = (frames - 1 - np.arange(frames))[:, None] * dt * a.speed
                pts[i] = np.asarray(a.position) - back * [math.cos(a.heading), math.sin(a.heading)]
                hd[i], av[i] = a.heading, True
        executed = state.positions[:, 1:]
        return cls(np.concatenate([pts, executed], 1), np.concatenate([hd, state.headings[:, 1:]], 1),
                   np.concatenate([av, np.ones(executed.shape[:2], dtype=bool)], 1), state.speeds)


def _headings_along(points: np.ndarray, current: float) -> np.ndarray:
    """Heading per frame from the motion, held while slow; the last frame is the agent's own heading."""
    out = np.full(len(points), current, dtype=np.float64)
    d = np.diff(points, axis=0)
    moving = np.linalg.norm(d, axis=-1) > MOVING
    last = current
    for k in range(len(points) - 2, -1, -1):  # walk back from the present
        if moving[k]:
            last = math.atan2(d[k, 1], d[k, 0])
        out[k] = last
    out[-1] = current
    return out


def build_context(tracks: Tracks, extent: np.ndarray, raster: maps.WorldRaster, history: int, dt: float) -> Context:
    pts, hd, av = tracks.points[:, -history:], tracks.headings[:, -history:], tracks.available[:, -history:]
    pos, heading = pts[:, -1], hd[:, -1]
    speeds = window_speeds(pts, dt)
    agents = range(len(pts))
    ego = np.stack([history_features(pts[i], hd[i], speeds[i], av[i], extent[i], pos[i], float(heading[i]))
                    for i in agents]).astype(np.float32)
    neigh = np.stack([neighbour_features(pts, hd, speeds, av, extent, i, MODEL_NEIGHBOURS)[0]
                      for i in agents]).astype(np.float32)
    crops = raster.crops(pos, heading)
    return Context(ego_past=torch.from_numpy(ego), neigh_past=torch.from_numpy(neigh),
                   raster=torch.from_numpy(crops), speed0=torch.tensor(tracks.speed, dtype=torch.float32),
                   world_from_agent=torch.tensor(np.concatenate([pos, heading[:, None]], 1), dtype=torch.float32))


# ---------------------------------------------------------------- objectives from the scene


def scene_objectives(scene: CrowdScene, raster: maps.WorldRaster, start: np.ndarray, time_now: float,
                     reached: list[int], horizon: int, dt: float, generator: torch.Generator,
                     value_fn: Optional[Callable] = None, steps: int = G.REFERENCE_STEPS) -> list[G.Objective]:
    """The guidance of one planning call for a `steps`-step sampler; `reached[i]` = how many of agent i's
    waypoints are done."""
    g = scene.guidance
    weights = weights_for(steps, g.weights)  # given and default weights scaled alike (weights.py)
    n = len(scene.agents)
    goal, step = np.zeros((n, 2)), np.zeros(n, dtype=np.int64)
    v_pref = np.array([max(a.speed, 0.1) for a in scene.agents])
    kind = np.zeros(n, dtype=np.int64)  # 0 none, 1 any-time, 2 at-time, 3 progress
    done = np.zeros(n, dtype=bool)  # past the final waypoint: stay there (distance and speed at every step)
    arrive = np.zeros(n, dtype=bool)  # heading for the final waypoint within the horizon: low speed after arrival
    for i, a in enumerate(scene.agents):
        if not g.waypoints or not a.waypoints:
            continue
        if reached[i] >= len(a.waypoints):  # done: stay at the last waypoint for the whole plan
            goal[i], done[i] = a.waypoints[-1].position, True
            continue
        w = a.waypoints[reached[i]]
        final = reached[i] == len(a.waypoints) - 1
        goal[i] = w.position
        dist = float(np.linalg.norm(goal[i] - start[i]))
        if w.time is not None:
            k = int(round((w.time - time_now) / dt)) - 1
            if 0 <= k < horizon:
                step[i], kind[i], arrive[i] = k, 2, final
                continue
            if k >= horizon:  # walk at the speed that arrives on time
                v_pref[i] = max(dist / (w.time - time_now), 0.3)
        kind[i] = 1 if dist < horizon * dt * v_pref[i] else 3
        arrive[i] = final and kind[i] == 1
    # Far goals: besides the progress hinge, aim at the point of the straight line to the goal that one
    # horizon at the preferred speed reaches, so that progress does not drift sideways.
    offset = goal - start
    length = np.maximum(np.linalg.norm(offset, axis=1, keepdims=True), 1e-6)
    subgoal = start + offset / length * np.minimum(length, horizon * dt * v_pref[:, None])
    t_goal, t_step = torch.tensor(goal, dtype=torch.float32), torch.tensor(step)
    t_subgoal = torch.tensor(subgoal, dtype=torch.float32)
    t_vpref = torch.tensor(v_pref, dtype=torch.float32)
    objectives = []
    mask = lambda k: torch.tensor(kind == k)
    if (kind == 1).any():
        objectives.append(G.Objective("waypoint", weights["waypoint"],
                                      lambda p: G.waypoint_any_time(p.positions, t_goal), mask(1)))
    if (kind == 2).any():
        objectives.append(G.Objective("waypoint_at_time", weights["waypoint"],
                                      lambda p: G.waypoint_at_time(p.positions, t_goal, t_step), mask(2)))
    if done.any():
        zero = torch.zeros(n, dtype=torch.long)
        objectives.append(G.Objective("waypoint_stay", weights["waypoint"],
                                      lambda p: G.waypoint_stay(p.positions, p.speeds, t_goal, zero), torch.tensor(done)))
    if arrive.any():
        # guidance only: a sample that never arrives has no arrival speed, so filtering by it would prefer
        # missing the waypoint; the planner's stop (FinalStops) ends the samples that do arrive
        objectives.append(G.Objective("arrival_speed", weights["waypoint"],
                                      lambda p: G.speed_after_arrival(p.positions, p.speeds, t_goal, REACHED),
                                      torch.tensor(arrive), select=False))
    if (kind == 3).any():
        objectives.append(G.Objective("global_waypoint", weights["global_waypoint"],
                                      lambda p: G.global_waypoint(p.positions, p.start, t_goal, t_vpref, p.dt),
                                      mask(3)))
        objectives.append(G.Objective("global_subgoal", weights["global_waypoint"],
                                      lambda p: G.waypoint_any_time(p.positions, t_subgoal), mask(3)))
    if g.agent_avoidance and n > 1:
        radii = torch.tensor(scene.radii(), dtype=torch.float32)
        objectives.append(G.agent_avoidance(weights["agent_avoidance"], radii, g.social_distance))
    if g.obstacle_avoidance and (scene.obstacles or scene.walkable):
        size = torch.tensor(2 * scene.radii(), dtype=torch.float32)
        walkable = G.WalkableMap(raster)
        objectives.append(G.Objective("obstacle_avoidance", weights["obstacle_avoidance"],
                                      lambda p: G.obstacle_collision(p.positions, p.headings, size, size, walkable)))
    if g.social_groups and scene.groups:
        index = {a.id: i for i, a in enumerate(scene.agents)}
        groups = [[index[m] for m in members] for members in scene.groups]
        objectives.append(G.Objective("social_groups", weights["social_groups"],
                                      lambda p: G.social_groups(p.positions, groups, generator)))
    if g.target_speed is not None:
        target = torch.full((n,), g.target_speed)
        objectives.append(G.Objective("target_speed", weights["target_speed"],
                                      lambda p: G.target_speed(p.speeds, target)))
    if g.speed_limit is not None:
        objectives.append(G.Objective("speed_limit", weights["speed_limit"],
                                      lambda p: G.speed_limit(p.speeds, g.speed_limit)))
    if "min_speed" in g.weights:  # opt-in: half the preferred speed
        v_min = 0.5 * t_vpref
        objectives.append(G.Objective("min_speed", weights["min_speed"],
                                      lambda p: G.min_speed(p.positions, p.start, v_min, p.dt)))
    if value_fn is not None:
        objectives.append(G.Objective("value", weights["value"], lambda p: G.value_function(p, value_fn)))
    return objectives


# ---------------------------------------------------------------- planning


def sampler_options(options: dict) -> SamplerOptions:
    unknown = set(options) - OPTION_KEYS
    if unknown:
        raise ValueError(f"TRACE planner: unknown option(s) {', '.join(sorted(unknown))}")
    o = {**DEFAULTS, **{k: v for k, v in options.items() if v is not None}}
    return SamplerOptions(samples=int(o["samples"]), steps=int(o["steps"]), w=float(o["guidance_weight_cfg"]),
                          mode=str(o["guidance_mode"]), through_denoiser=bool(o["through_denoiser"]),
                          selection=str(o["selection"]))


@dataclass
class _RunMemory:
    """What the plans of one run share: the scene's raster, the guidance's random generator (one stream over
    every replan, so a run is seeded as a whole) and how many plans came before (each plan's sampling seed)."""
    raster: maps.WorldRaster
    generator: torch.Generator
    plans: int = 0


class TracePlanner:
    """Guided TRACE sampling of every agent's next horizon (5.2 s at 10 Hz) from the loop's state.

    `options`: DEFAULTS' keys, plus "weights" (a weights file; or the `weights` argument) and "value_fn" (a
    value-function guidance). Each Plan's extras: the chosen sample per agent and every objective's loss
    per sample (`trace_chosen_sample` (N,), `trace_loss_<name>` (N, S))."""
    name = "trace"
    locked = None  # locked.LockedPaths: agents kept on given paths; guidance and the choice see those paths

    def __init__(self, weights: Optional[str | Path] = None, options: Optional[dict] = None):
        options = dict(options or {})
        weights = options.pop("weights", None) or weights
        self.value_fn = options.pop("value_fn", None)
        self.options = sampler_options(options)
        self.model, self.cfg = load_model(weights)
        self.schedule = Schedule.from_config(self.cfg.diffusion, min(self.options.steps, self.cfg.diffusion.steps))

    def plan(self, state: CrowdState, progress: Optional[Progress] = None) -> Plan:
        scene, model_cfg = state.scene, self.cfg.model
        dt, horizon = model_cfg.dt, model_cfg.horizon
        if abs(state.dt - dt) > 1e-9:
            raise ValueError(f"TRACE planner: the weights plan at {dt} s steps, the state is at {state.dt} s")
        memory = state.planner_state if isinstance(state.planner_state, _RunMemory) else _RunMemory(
            maps.WorldRaster.from_scene(scene), torch.Generator().manual_seed(scene.seed))
        tracks = Tracks.of(state, model_cfg.history_frames)
        extent = np.repeat(2 * scene.radii()[:, None], 2, 1)
        reached = state.next_waypoints()
        ctx = build_context(tracks, extent, memory.raster, model_cfg.history_frames, dt)
        guided = self.options.mode != "none"
        objectives = scene_objectives(scene, memory.raster, tracks.points[:, -1], state.time, reached, horizon, dt,
                                      memory.generator, self.value_fn, len(self.schedule.timesteps)) if guided else []
        stops = FinalStops(scene, reached, tracks.points[:, -1], tracks.headings[:, -1], dt)
        use_stops = scene.guidance.waypoints and guided
        finalise = stops if use_stops else None
        if self.locked is not None:
            objectives, finalise = self.locked.pin_trace(state, horizon, objectives, finalise)
        result = sample(self.model, self.schedule, ctx, objectives, self.options, seed=scene.seed * 1000 + memory.plans,
                        progress=progress, finalise=finalise)
        pos, head = result.best()
        rows = np.arange(len(pos))
        speeds = result.speeds[rows, result.chosen]
        if use_stops:  # standing still from the step the stop holds an agent
            speeds = np.where(stops.held[rows, result.chosen][:, None] <= np.arange(horizon), 0.0, speeds)
        extras = {"trace_chosen_sample": result.chosen, **{f"trace_loss_{k}": v for k, v in result.losses.items()}}
        return Plan(positions=pos, headings=head, dt=dt, speeds=speeds, extras=extras,
                    planner_state=_RunMemory(memory.raster, memory.generator, memory.plans + 1))


class FinalStops:
    """The sampler's `finalise` hook: `hold_at_final_waypoint` applied to every sample of every agent, so
    the sample choice (and the other agents' avoidance in it) sees agents stopping where they will stop.
    `held` (N, S): the first standing step of each sample (T where it does not stop)."""

    def __init__(self, scene: CrowdScene, reached: list[int], start: np.ndarray, start_heading: np.ndarray, dt: float):
        self.scene, self.reached, self.start, self.start_heading, self.dt = scene, reached, start, start_heading, dt
        self.held: Optional[np.ndarray] = None

    def __call__(self, plans: G.Plans) -> G.Plans:
        pos, head = plans.positions.numpy().copy(), plans.headings.numpy().copy()
        original = pos.copy()
        n, s = head.shape[:2]
        self.held = np.stack([hold_at_final_waypoint(self.scene, self.reached, self.start, self.start_heading,
                                                     pos[:, k], head[:, k], self.dt) for k in range(s)], 1)
        changed = ~np.all(pos == original, axis=(-1, -2))  # (N, S)
        speeds = plans.speeds.numpy().copy()
        if changed.any():
            steps = np.diff(np.concatenate([np.broadcast_to(self.start[:, None, None], (n, s, 1, 2)), pos], 2), axis=2)
            speeds = np.where(changed[..., None], np.linalg.norm(steps, axis=-1) / self.dt, speeds)
        as_tensor = lambda a: torch.as_tensor(a, dtype=plans.positions.dtype)
        return G.Plans(positions=as_tensor(pos), headings=as_tensor(head), speeds=as_tensor(speeds),
                       start=plans.start, dt=plans.dt)


def hold_at_final_waypoint(scene: CrowdScene, reached: list[int], start: np.ndarray, start_heading: np.ndarray,
                           pos: np.ndarray, head: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """In place: an agent heading for (or past) its final waypoint whose plan enters HOLD_RADIUS of it (or is
    already inside) settles onto the waypoint from that step. A plan that passes the waypoint within
    PASS_RADIUS and then walks away (the waypoint is taken by someone standing there, or guidance was too
    weak to bend the path) settles instead onto its point of closest approach, as a walker stops next to
    an occupied spot rather than walking on. Settling is a cubic Hermite curve from the velocity at that
    step to rest on the target, lasting 2 gap / speed (constant deceleration along the line to it, so no
    overshoot; speeds below SETTLE_SPEED count as SETTLE_SPEED), heading frozen, then standing still.
    Returns per agent the first step at which it stands still (pos.shape[1] where not held)."""
    horizon = pos.shape[1]
    held = np.full(len(pos), horizon)
    for i, a in enumerate(scene.agents):
        if not a.waypoints or reached[i] < len(a.waypoints) - 1:
            continue
        goal = np.asarray(a.waypoints[-1].position, dtype=np.float64)
        if np.linalg.norm(start[i] - goal) < HOLD_RADIUS:
            k, target = -1, goal
        else:
            target = _settle_target(pos[i], goal)
            if target is None:
                continue
            k = int(np.flatnonzero(np.linalg.norm(pos[i] - target, axis=-1) < HOLD_RADIUS)[0])
        p0, h0 = (start[i], start_heading[i]) if k < 0 else (pos[i, k].copy(), head[i, k])
        v0 = np.zeros(2) if k < 0 else (p0 - (pos[i, k - 1] if k > 0 else start[i])) / dt
        gap = float(np.linalg.norm(target - p0))
        duration = max(2 * gap / max(float(np.linalg.norm(v0)), SETTLE_SPEED), dt)
        m = math.ceil(duration / dt)
        u = np.clip(np.arange(1, horizon - k) / m, 0, 1)[:, None]
        h10, h01 = u * (1 - u) ** 2, u * u * (3 - 2 * u)
        pos[i, k + 1:] = p0 + (target - p0) * h01 + (m * dt) * v0 * h10
        head[i, k + 1:] = h0
        held[i] = min(horizon, k + 1 + m)
    return held


def _settle_target(path: np.ndarray, goal: np.ndarray) -> Optional[np.ndarray]:
    """Where a plan (T, 2) should stop for its final waypoint: the waypoint once the plan enters HOLD_RADIUS;
    the closest approach when it passes within PASS_RADIUS and then draws away by more than PASS_AWAY;
    otherwise None (still on its way)."""
    d = np.linalg.norm(path - goal, axis=-1)
    if (d < HOLD_RADIUS).any():
        return goal
    k = int(d.argmin())
    if d[k] < PASS_RADIUS and d[k:].max() > d[k] + PASS_AWAY:
        return path[k].copy()
    return None
