"""TRACE as a CrowdScene planner for the replanning loop: `TracePlanner(...).plan(state) -> Plan`.

Every agent is planned jointly (all agents x samples in one batch), one 5.2 s horizon from the state's
present; the loop (`loop.py`) executes 2 s of it and replans from the executed state, whose motion
becomes the new history (before t = 0 the history is the scene's `past`, or walking at the preferred
speed).

Where each agent heads (`targets`, issue 12; docs/results/trace_authored.md has the before/after
benchmark): its first unreached waypoint (`CrowdState.next_waypoints`), reached along a route (`Routes`:
the ORCA baseline's roadmap corners round obstacles, then the waypoints after it). The guidance holds the
plan to the route's points at several steps of the horizon (`guidance.waypoint_path`, ROUTE_STEPS), walked
at the preferred speed or, with a timed waypoint ahead, at the speed that arrives on time over the route's
length (a timed route, never past a timed waypoint before its time, and kept up to a timed final waypoint
in the horizon); a waypoint within reach also gets the any-time loss (timed and in the horizon: the at-time
loss, for a final one scored on the samples before the path edits below; one that MAX_SPEED cannot make on
time is late and aimed at any time). Head-on routes step to their right
(`_keep_right`); walking groups share a pace and, bound for one place, a formation (`_pace_groups`).
Agents whose final waypoints are too close to all stand on get stand spots around them (`stand_spots`),
and stand closer to each other there than the social distance.

Guidance is soft (with the bundled weights and 10 steps plans hover 0.5-0.8 m off a waypoint), so every
sample is then edited as it will be executed (`Stops` -> `edit_path`), before the samples are scored and
chosen, so the choice, and the other agents' avoidance in it, sees where agents really go: a plan that
comes within HOLD_RADIUS of its stand spot settles onto it and stands (`settle`: a cubic to rest, no
overshoot), one passing within PASS_RADIUS turns in to it; one passing an intermediate waypoint (or a
timed one at its step) within SNAP_RADIUS is bent through it (`bend`), so that routes progress; an agent
early at a timed waypoint waits on it until its time; one facing away from its route (or facing an
obstacle with its route well to one side) stops and turns round first (`turn_round`). An edit that would
take a path into an obstacle is undone. With obstacle avoidance, the chosen plan that still comes inside
its disc of an obstacle is bent out sideways (`off_obstacles`), or, where it goes through a thin wall,
stopped before it (`stop_short`).

Sample choice: with agent avoidance or groups on, the planner's default is the joint choice
(`joint_selection`; the reference's one index per scene is `selection="scene"`). On the demo scene and
a 20-agent crossing (docs/results/trace_scenes.md, 3 seeds, the planner before issue 12) it took the
mean distance of plan ends to the last waypoints from 1.35 to 0.43 m (demo) and 1.83 to 0.39 m (crossing),
and agent collisions from 0.4-0.6 to 0.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from .. import maps
from ..crowd_state import EARLY, REACHED, CrowdState, Plan
from ..data.features import MODEL_NEIGHBOURS, history_features, neighbour_features
from ..progress import Progress
from ..scene import CrowdScene
from . import guidance as G
from .config import TraceConfig
from .diffusion import Normaliser, Schedule
from .model import TraceModel
from .sampler import Context, FixedPaths, SamplerOptions, WarmStart, sample
from .weights import weights_for

ASSETS = Path(__file__).resolve().parents[2] / "assets" / "trace"
DEFAULT_WEIGHTS_FILE = ASSETS / "trace.pt"
HOLD_RADIUS = 1.0  # metres: within this of its stand spot a plan settles onto it and stops
PASS_RADIUS = 3.0  # metres: a plan passing its stand spot this close and walking away turns in to it
PASS_AWAY = 0.5  # metres it must draw away after the closest approach to count as passing
SETTLE_SPEED = 0.4  # m/s: a slower (or standing) agent settles onto its final waypoint as if at this speed
MOVING = 0.02  # metres per frame: slower frames keep the previous heading
# metres: a plan passing an intermediate or timed waypoint this close is bent through it (1.5 m let plans
# cut the corner at a route's turn by 1.6-1.8 m, and the agent walked back to it: bench/scenes/long_60s.json)
SNAP_RADIUS = 2.0
MAX_BEND = 1.0  # m/s: the most sideways speed a bend may add (a larger miss is left to the next plans)
BEND_FADE = 15  # steps over which a bend fades back into the sampled path after the waypoint
SPOT_MARGIN = 0.05  # metres between the discs of agents standing around one shared final waypoint
CONVERGING = 0.5  # cosine: agents sharing a final waypoint whose approaches differ by more than 60 degrees converge
MAX_SPEED = 2.0  # m/s: the fastest a timed waypoint may ask an agent to walk
HURRY = 1.3  # times its preferred speed an agent walks at most to reach the end of its route within the scene
END_MARGIN = 1.0  # seconds before the scene's end by which a hurrying agent arrives (it settles onto its spot)
ROUTE_STEPS = (9, 19, 29, 39, 51)  # horizon steps at which plans are held to their route's points
ROUTE_SLACK = 0.4  # metres off a route's point that cost nothing (room to step aside)
FORMATION = 2.0  # metres: group members whose goals lie this close to theirs' mean walk in formation
# an agent whose route starts further round than this from its heading turns first: pushed aside in a
# crowd, an agent 45-100 degrees off its route had all 20 samples walk on along its history, none turning
# back to its goal, and it walked past it (bench/scenes/plaza_dense.json; 100 degrees before session 16)
TURN_AROUND = math.radians(60)
# ... and further round than TURN_BLOCKED where an obstacle lies within BLOCKED_AHEAD straight ahead: the
# model walks on into it (eval system's obstacle setting: bodies that start facing a box 0.8-1.6 m away,
# their route leading round its corner 60-90 degrees off, walked every sample into it; in a corridor, an
# agent 33 degrees off its route, facing the wall, walked backwards; 45 degrees before session 16)
TURN_BLOCKED = math.radians(25)
BLOCKED_AHEAD = 1.5  # metres
TURN_BACK = math.radians(100)  # a route turning back further than this at a waypoint stops and turns there
TURN_RATE = 3.0  # rad/s it turns at, standing
STOP_DECELERATION = 2.0  # m/s^2 it stops at before turning
# (pace, wait) an agent yields with, to let another pass: its plan after standing `wait` steps, or at `pace`
# times its speed, least delay first; standing (0, 0) last (in the scene's last plan it would stand to the end)
YIELDS = ((1.0, 5), (1.0, 10), (0.5, 0), (1.0, 20), (0.0, 0))
SEPARATE_STEPS = 20  # plan steps (the part the loop executes before replanning) kept free of overlaps
DEPTH_GAIN = 0.01  # metres of summed overlap depth a jam's easing step must remove
DETOUR_BENDS = 4  # bends a plan may take to step round the plans in its way (`_detour`)
DETOUR_WALKING = 0.5  # metres a plan must cover in the executed steps for `_detour` to bend it
DETOUR_MARGIN = 0.05  # metres beyond touching that a detour passes the plans in its way and obstacles by
OBSTACLE_BENDS = 4  # bends a chosen plan may take out of an obstacle's way (`off_obstacles`)
OBSTACLE_SIDEWAYS = 0.5  # `off_obstacles` bends a plan only where more room lies this much to its side
STOP_SHORT_STEPS = 5  # steps over which a plan into a wall comes to rest before it (`stop_short`)
# metres: a centre closer than this to an obstacle counts as in it for `stop_short` (the raster's pixel is
# 0.083 m: a centre 0.03 m inside the doorway's wall read 0.05 m outside)
STOP_SHORT_DEPTH = 0.1
HALT_OVERLAP = 0.1  # metres two discs may overlap by in a plan before both agents stop short (the score: 0.5 m)
CLEAR_TOLERANCE = 0.05  # metres a body may touch an obstacle by before a path edit counts as taking it in
DEFAULTS = {"samples": 20, "steps": 10, "guidance_weight_cfg": 0.0, "guidance_mode": "clean", "through_denoiser": True,
            "selection": "joint", "solver": "auto", "eta": None, "guidance_scale": None,  # None: the solver's default
            "warm_steps": None}
# "halt_touching": see `_halt`; True for the closed loop with physics (pipeline.run_pipeline), where touching discs
# are touching bodies
OPTION_KEYS = set(DEFAULTS) | {"weights", "value_fn", "halt_touching"}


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
    from ..assets_check import verify_asset
    for bundled in (path, config):  # every reader of TRACE weights (planner, evaluation, training --init)
        verify_asset(bundled)
    return _load(str(path.resolve()), path.stat().st_mtime)


@functools.lru_cache(maxsize=2)
def _load(path: str, mtime: float) -> tuple[TraceModel, TraceConfig]:
    from ..errors import UNREADABLE, unreadable_asset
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


# ---------------------------------------------------------------- where each agent heads


class Routes:
    """Routes between points around the scene's obstacles: the ORCA baseline's roadmap (`orca._Roadmap`,
    nodes at the grown obstacles' corners), so a goal behind an obstacle gets subgoals that lead round it.
    Legs between two waypoints are cached (they do not change over a run)."""

    def __init__(self, scene: CrowdScene):
        self.roadmap, self._legs = None, {}
        if scene.obstacles or scene.walkable:
            import rvo2

            from ..orca import _Roadmap, add_obstacles
            sim = rvo2.PyRVOSimulator(0.1, 1.0, 1, 1.0, 1.0, 0.3, 1.0)
            polygons = [o.polygon for o in scene.obstacles]
            add_obstacles(sim, polygons, scene.walkable)
            self.roadmap = _Roadmap(sim, polygons, scene.walkable, float(scene.radii().max()))

    def leg(self, a, b, cache: bool = False) -> np.ndarray:
        """(K, 2) the corners from `a` to `b`, `b` last (just `b` where it is in sight)."""
        key = (tuple(a), tuple(b))
        if key in self._legs:
            return self._legs[key]
        out = self.roadmap.path(np.asarray(a, float), b) if self.roadmap is not None else np.asarray([b], float)
        if cache:
            self._legs[key] = out
        return out

    def route(self, start: np.ndarray, waypoints: list) -> tuple[np.ndarray, list[float]]:
        """The polyline from `start` through `waypoints` (positions) and the arc length at each waypoint."""
        points, arcs, length = [np.asarray(start, float)], [], 0.0
        for k, w in enumerate(waypoints):
            leg = self.leg(points[-1] if k == 0 else waypoints[k - 1], w, cache=k > 0)
            for q in leg:
                length += float(np.linalg.norm(q - points[-1]))
                points.append(np.asarray(q, float))
            arcs.append(length)
        return np.array(points), arcs


def along(points: np.ndarray, distance: float) -> np.ndarray:
    """The point `distance` metres along a polyline (K, 2) (its end beyond its length)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    for k, length in enumerate(seg):
        if distance <= length and length > 0:
            return points[k] + (points[k + 1] - points[k]) * (distance / length)
        distance -= length
    return points[-1].copy()


def stand_spots(scene: CrowdScene, walkable: "G.WalkableMap") -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) where each agent stands at the end of its route, and (N,) which shared spot it is at (-1: its
    own). Its final waypoint, or, where agents' final waypoints are too close for all to stand on (closer
    than two radii plus the social distance), a spot of a hexagonal packing around their mean, two radii
    and SPOT_MARGIN apart (within 1 m of it for up to seven agents) and clear of obstacles. Agents take
    spots in the order they should arrive (straight-line time), each the free spot nearest its own
    waypoint, ties to the far side from where it comes, so that early arrivals do not stand in the way of
    later ones; agents sharing one waypoint that converge on it from different sides (CONVERGING) instead
    stand round it on the side they come from, the first to arrive on it and the last to arrive choosing
    first, so that no one walks round standing agents to a spot beyond them. Where the waypoints differ
    each then steps toward its own as far as the spacing and obstacles let it (`_toward_own`): two
    waypoints 0.47 m apart (the demo's) end 0.65 m apart near their own, not one of them 0.86 m off."""
    n = len(scene.agents)
    spots = np.array([a.waypoints[-1].position if a.waypoints else a.position for a in scene.agents], float)
    radii = scene.radii()
    has = np.array([bool(a.waypoints) for a in scene.agents])
    clash = np.linalg.norm(spots[:, None] - spots[None], axis=-1) < radii[:, None] + radii[None] + scene.guidance.social_distance
    label, cluster = np.arange(n), np.full(n, -1)
    for i in range(n):  # connected components of clashing final waypoints
        for j in np.flatnonzero(clash[i] & has & has[i]):
            label[label == label[j]] = label[i]
    for group in np.unique(label):
        members = np.flatnonzero((label == group) & has)
        if len(members) < 2:
            continue
        centre, cluster[members] = spots[members].mean(0), group
        spacing = 2 * radii[members].max() + SPOT_MARGIN
        own = np.array([scene.agents[i].waypoints[-1].position for i in members], float)
        # where their waypoints differ, a ring more to choose each one's nearest from, a raster pixel further
        # from obstacles (clearance is read per pixel); one shared waypoint: the packing's nearest slots
        distinct = np.ptp(own, axis=0).max() > 1e-6
        radius = radii[members].max() + (1.0 / walkable.raster.ppm if distinct else 0.0)
        slots = _packing(centre, len(members) + (6 if distinct else 0), spacing, radius, walkable)
        came = np.array([scene.agents[i].waypoints[-2].position if len(scene.agents[i].waypoints) > 1
                         else scene.agents[i].position for i in members], float)
        eta = np.linalg.norm(came - centre, axis=1) / np.maximum([scene.agents[i].speed for i in members], 0.1)
        free = np.ones(len(slots), bool)
        order = np.argsort(eta, kind="stable")
        side = came - centre
        side = side / np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-9)
        if distinct or (side @ side.T).min() > CONVERGING:  # each the free slot nearest its own waypoint (the
            # centre where they share one), ties to the far side: one stream fills the spot from the far side
            picks = [(m, np.linalg.norm(slots - own[m], axis=1) + 0.1 * np.linalg.norm(slots - (centre - side[m] * spacing), axis=1))
                     for m in order]
        else:  # flows converging on one waypoint from different sides: the first to arrive on it, then the last
            # to arrive first, each on the side it comes from (filled from the far side, the exit flows' last
            # arrival walked round standing agents to a slot beyond them and stopped 1 m short)
            picks = [(order[0], np.linalg.norm(slots - centre, axis=1))]
            picks += [(m, np.linalg.norm(slots - (centre + side[m] * spacing), axis=1)) for m in order[:0:-1]]
        for m, cost in picks:
            k = int(np.argmin(np.where(free, cost, np.inf)))
            free[k] = False
            spots[members[m]] = slots[k]
        spots[members] = _toward_own(spots[members], own, order, spacing, radius, walkable)
    return spots, cluster


def _toward_own(spots: np.ndarray, own: np.ndarray, order: np.ndarray, spacing: float, radius: float,
                walkable: "G.WalkableMap", sweeps: int = 3) -> np.ndarray:
    """Spots (M, 2) at least `spacing` apart, each moved (in `order`, a few sweeps) along the line to its agent's
    own waypoint (M, 2) by the largest step (all of it, or a half, a quarter, ...) that keeps them `spacing` apart
    and clear of obstacles by `radius`. Agents sharing one waypoint keep their packing (the centre's agent is
    on it, the others are blocked by it)."""
    spots = spots.copy()
    for _ in range(sweeps):
        for m in order:
            others = np.delete(spots, m, axis=0)
            for fraction in 0.5 ** np.arange(6):
                p = spots[m] + fraction * (own[m] - spots[m])
                if (np.linalg.norm(others - p, axis=1) >= spacing - 1e-9).all() and walkable.clearance(p[None])[0] >= radius:
                    spots[m] = p
                    break
    return spots


def _packing(centre: np.ndarray, count: int, spacing: float, radius: float, walkable: "G.WalkableMap") -> np.ndarray:
    """`count` points of a hexagonal lattice `spacing` apart around `centre`, nearest first, with a body's clearance
    from obstacles (the centre itself kept whatever its clearance: it is the artist's waypoint)."""
    rings = 1
    while True:
        r = np.arange(-2 * rings, 2 * rings + 1)
        i, j = np.meshgrid(r, r, indexing="ij")
        pts = centre + spacing * np.stack([i + 0.5 * j, j * math.sqrt(3) / 2], -1).reshape(-1, 2)
        d = np.linalg.norm(pts - centre, axis=1)
        clear = (walkable.clearance(pts) >= radius) | (d < 1e-9)
        pts = pts[clear][np.argsort(d[clear], kind="stable")]
        if len(pts) >= count or rings > 8:
            return pts[:max(count, 1)]
        rings += 1


@dataclass
class Targets:
    """What one plan aims each agent at (built by `targets`). Waypoint indices are into agent.waypoints."""
    target: np.ndarray  # (N,) index of the waypoint aimed for (len(waypoints) when done; -1 no waypoints)
    goal: np.ndarray  # (N, 2) that waypoint's position (the stand spot for a final one)
    reach: np.ndarray  # (N,) bool: the goal is within one horizon's walk (any-time / at-time loss on it)
    step: np.ndarray  # (N,) its step index in the horizon where it is timed and within it, else -1
    final: np.ndarray  # (N,) bool: the goal is the end of the route
    done: np.ndarray  # (N,) bool: standing at the end of the route
    route: np.ndarray  # (N, K, 2) where the route has them at the ROUTE_STEPS of the horizon
    wait: np.ndarray  # (N,) step until which the agent stands at its (timed) goal before walking on, -1 none
    wait_at: np.ndarray  # (N, 2) where it waits
    speed: np.ndarray  # (N,) the speed the route is walked at (preferred, or what arrives on time)
    timed: np.ndarray  # (N,) bool: the route's speed is set by a timed waypoint ahead
    line: list  # per agent its route's polyline (K, 2) from its position (None without one)
    turn: np.ndarray  # (N,) radians from its heading to its route where it must turn round first, else 0

    @property
    def walking(self) -> np.ndarray:
        """(N,) bool: the route applies (an agent with waypoints left to walk to)."""
        return np.array([line is not None for line in self.line], dtype=bool)


def targets(scene: CrowdScene, routes: Routes, spots: np.ndarray, start: np.ndarray, time_now: float,
            reached: list[int], horizon: int, dt: float, headings: Optional[np.ndarray] = None,
            clear: Optional[Callable[[np.ndarray], np.ndarray]] = None) -> Targets:
    """Per agent: its first unreached waypoint (a final one is its stand spot), whether it is within reach
    of the horizon, and the route's points at ROUTE_STEPS (see the module docstring). An agent within
    HOLD_RADIUS of a timed waypoint well before its time waits there (`wait`), aiming meanwhile at the
    waypoint after it; one whose route starts more than TURN_AROUND from its `headings` (TURN_BLOCKED where
    it faces an obstacle) turns round first.
    `clear(points (..., 2)) -> (...)` bool: where a body may stand (group formations keep to it)."""
    n, span = len(scene.agents), horizon * dt
    t = Targets(target=np.full(n, -1), goal=start.copy(), reach=np.zeros(n, bool), step=np.full(n, -1),
                final=np.zeros(n, bool), done=np.zeros(n, bool),
                route=np.repeat(start[:, None], len(ROUTE_STEPS), 1),
                wait=np.full(n, -1), wait_at=start.copy(), speed=np.array([max(a.speed, 0.1) for a in scene.agents]),
                timed=np.zeros(n, bool), line=[None] * n, turn=np.zeros(n))
    for i, a in enumerate(scene.agents):
        if not a.waypoints:
            continue
        k = reached[i]
        positions = [w.position for w in a.waypoints[:-1]] + [tuple(spots[i])]
        gap = np.linalg.norm(start[i] - positions[min(k, len(positions) - 1)])
        if k < len(a.waypoints) - 1 and a.waypoints[k].time is not None and gap < HOLD_RADIUS \
                and a.waypoints[k].time - time_now > gap / max(a.speed, 0.1) + EARLY:  # there early: wait
            t.wait[i] = int(round((a.waypoints[k].time - time_now) / dt)) - 1
            t.wait_at[i] = positions[k]
            k += 1
        t.target[i] = k
        if k >= len(a.waypoints) or (k == len(a.waypoints) - 1 and np.linalg.norm(start[i] - spots[i]) < HOLD_RADIUS):
            t.goal[i], t.done[i], t.final[i] = spots[i], True, True
            continue
        line, arcs = routes.route(start[i], positions[k:])
        t.goal[i], t.final[i] = positions[k], k == len(a.waypoints) - 1
        timed = next((j for j in range(k, len(a.waypoints)) if a.waypoints[j].time is not None), None)
        if timed is not None and t.wait[i] < 0:  # on time: slower toward it, hurrying (only) before it
            left = a.waypoints[timed].time - time_now
            on_time = arcs[timed - k] / left if left > dt else t.speed[i]
            t.speed[i] = min(on_time if timed == k else max(on_time, t.speed[i]), MAX_SPEED)
            t.timed[i] = True
        elif timed is None and t.wait[i] < 0:  # the scene's end is the route's deadline: hurry (a little) to make it
            need = arcs[-1] / max(scene.duration - time_now - END_MARGIN, dt)
            if t.speed[i] < need <= HURRY * t.speed[i]:
                t.speed[i] = min(need, MAX_SPEED)
        if a.waypoints[k].time is not None and t.wait[i] < 0:
            step = int(round((a.waypoints[k].time - time_now) / dt)) - 1
            # late (out of reach by its step at MAX_SPEED): aimed at any time, the route at MAX_SPEED
            on_time = 0 <= step < horizon and arcs[0] <= (step + 1) * dt * MAX_SPEED
            t.step[i] = step if on_time else -1
        t.reach[i] = arcs[0] <= span * t.speed[i] or t.step[i] >= 0
        # the route's points at ROUTE_STEPS: walked at the route's speed from now (a waiting agent's samples
        # are walked after its wait, so from now as well), up to a timed waypoint in the horizon at its step
        # and on from there at the preferred speed, never past a later timed waypoint before its time, and
        # standing at the end of the route (a timed final waypoint in the horizon keeps its route too: the
        # at-time loss alone says nothing of the pace before its step, and the choice then took samples
        # that rushed there at 3-4 m/s and were settled onto it early)
        steps = np.asarray(ROUTE_STEPS) + 1
        ahead = steps * dt * t.speed[i]
        if headings is not None and len(line) > 1 and t.wait[i] < 0:
            way = math.atan2(*(line[1] - line[0])[::-1])
            t.turn[i] = math.remainder(way - headings[i], 2 * math.pi)
            blocked = clear is not None and _blocked_ahead(start[i], headings[i], clear)
            t.turn[i] *= abs(t.turn[i]) > (TURN_BLOCKED if blocked else TURN_AROUND)
        if t.step[i] >= 0:
            ahead = np.where(steps <= t.step[i] + 1, arcs[0] * steps / (t.step[i] + 1),
                             arcs[0] + (steps - t.step[i] - 1) * dt * a.speed)
        elif timed is not None and a.waypoints[timed].time > time_now + span:
            ahead = np.minimum(ahead, arcs[timed - k])
        if t.reach[i] and not t.final[i]:  # where the route turns back at the waypoint, it stops and turns first
            delay = _turn_back_delay(line, arcs[0], t.speed[i])
            ahead = np.where(ahead > arcs[0], np.maximum(arcs[0], ahead - delay * t.speed[i]), ahead)
        t.route[i] = [along(line, d) for d in ahead]
        t.line[i] = line
    _keep_right(scene, t, start)
    for m in _pace_groups(scene, t, start, span):
        for i in m:
            t.route[i] = [along(t.line[i], d) for d in (np.asarray(ROUTE_STEPS) + 1) * dt * t.speed[i]]
        offset = t.goal[m] - t.goal[m].mean(0)
        if np.linalg.norm(offset, axis=1).max() <= FORMATION:  # one destination: walk it in formation
            formation = t.route[m].mean(0) + offset[:, None]  # (M, K, 2)
            # where routes part round an obstacle their mean runs into it: there each keeps its own
            ok = np.ones(formation.shape[:2], bool) if clear is None else clear(formation)
            t.route[m] = np.where(ok[..., None], formation, t.route[m])
    return t


def _turn_back_delay(line: np.ndarray, arc: float, speed: float) -> float:
    """Seconds an agent loses where its route `line` turns back by more than TURN_BACK at its waypoint
    `arc` metres along it: stopping, turning standing at TURN_RATE, walking off again. Without it the
    route's later points ran back from the waypoint at once, so the choice took samples that turned back
    short of it (a single agent 1.5 m short of a corner it walked towards hovered there for 10 s)."""
    before = along(line, arc) - along(line, max(arc - 0.5, 0.0))
    after = along(line, arc + 0.5) - along(line, arc)
    norms = float(np.linalg.norm(before) * np.linalg.norm(after))
    if norms < 1e-9:
        return 0.0
    angle = math.acos(float(np.clip(before @ after / norms, -1.0, 1.0)))
    return angle / TURN_RATE + 2 * speed / STOP_DECELERATION if angle > TURN_BACK else 0.0


def _keep_right(scene: CrowdScene, t: Targets, start: np.ndarray) -> None:
    """Agents whose routes meet head-on in the horizon (closer than two radii plus the social distance,
    walking opposite ways; routes read every 0.2 s between their points) each move all their route points
    to their right by what is missing, so that both pass on the same side (held to one line each, agent
    avoidance alone lost to the route: head-on collisions in a corridor)."""
    walking = np.flatnonzero(t.walking & (t.turn == 0))
    if len(walking) < 2:
        return
    steps = np.concatenate([[-1], ROUTE_STEPS])
    fine = np.arange(0, steps[-1] + 1, 2)
    knots = np.concatenate([start[walking, None], t.route[walking]], 1)  # (W, K + 1, 2)
    path = np.stack([np.stack([np.interp(fine, steps, k[:, d]) for d in range(2)], -1) for k in knots])  # (W, F, 2)
    way = t.route[walking, -1] - start[walking]
    way = way / np.maximum(np.linalg.norm(way, axis=1, keepdims=True), 1e-9)
    right = np.stack([way[:, 1], -way[:, 0]], -1)
    radii = scene.radii()[walking]
    need = radii[:, None] + radii[None] + scene.guidance.social_distance  # (W, W)
    gap = np.linalg.norm(path[:, None] - path[None], axis=-1).min(-1)  # (W, W) closest approach
    meet = (gap < need) & ((way @ way.T) < -0.5)
    t.route[walking] += (np.maximum(need - gap, 0) * meet).max(axis=1)[:, None, None] * right[:, None]


def _pace_groups(scene: CrowdScene, t: Targets, start: np.ndarray, span: float) -> list[np.ndarray]:
    """Walking group members on untimed routes walk at their group's slowest route speed (preferred, or
    hurrying for the scene's end), less what they are ahead of the group's centre (more what they are
    behind), along the group's mean heading to its goals, so that gaps close within one horizon; the
    social-groups loss alone let a member that detoured round an obstacle trail by metres. Returns the
    paced members of each group."""
    paced = []
    index = {a.id: i for i, a in enumerate(scene.agents)}
    for members in scene.groups:
        m = np.array([index[g] for g in members
                      if t.line[index[g]] is not None and not t.timed[index[g]]
                      and t.wait[index[g]] < 0], dtype=np.int64)
        if len(m) < 2:
            continue
        heading = (t.goal[m] - start[m]).mean(0)
        heading = heading / max(float(np.linalg.norm(heading)), 1e-9)
        ahead = (start[m] - start[m].mean(0)) @ heading
        slowest = min(max(t.speed[k], 0.1) for k in m)  # a hurrying member (the scene's end) hurries them all
        t.speed[m] = np.clip(slowest - ahead / span, 0.5 * slowest, 1.5 * slowest)
        paced.append(m)
    return paced


# ---------------------------------------------------------------- objectives from the scene


def scene_objectives(scene: CrowdScene, raster: maps.WorldRaster, plan: Targets, generator: torch.Generator,
                     value_fn: Optional[Callable] = None, steps: int = G.REFERENCE_STEPS,
                     cluster: Optional[np.ndarray] = None) -> list[G.Objective]:
    """The guidance of one planning call for a `steps`-step sampler, aiming at `plan` (see `targets`):
    the any-time loss on a goal within reach (the at-time loss where it is timed in the horizon), the
    low-speed objective after arrival at the end of the route, the stay loss once there, and the route's
    points (`route`; `timed_route`, as firm as a waypoint, where a timed waypoint sets its speed).
    `cluster` (N,): the shared stand spot of each agent (-1 none), whose agents avoid each other at
    SPOT_MARGIN instead of the social distance."""
    g = scene.guidance
    weights = weights_for(steps, g.weights)  # given and default weights scaled alike (weights.py)
    n = len(scene.agents)
    t_goal, t_step = torch.tensor(plan.goal, dtype=torch.float32), torch.tensor(plan.step)
    t_route = torch.tensor(plan.route, dtype=torch.float32)
    t_vpref = torch.tensor(plan.speed, dtype=torch.float32)
    on = g.waypoints & (plan.target >= 0) & (plan.turn == 0)  # samples of a turning agent are turned, not guided
    any_time, at_time = on & plan.reach & (plan.step < 0) & ~plan.done, on & (plan.step >= 0) & ~plan.done
    done, arrive = on & plan.done, on & plan.final & plan.reach & ~plan.done
    walking = on & plan.walking & ~plan.done
    objectives = []
    mask = lambda m: torch.tensor(m)
    if any_time.any():
        objectives.append(G.Objective("waypoint", weights["waypoint"],
                                      lambda p: G.waypoint_any_time(p.positions, t_goal), mask(any_time)))
    # a final one is scored before the stop edit, which settles a sample that rushed there early onto it (the
    # choice then preferred samples at 3-4 m/s on the demo over those on the on-time pace); an intermediate
    # one after it (the bend at its step is what the agent walks)
    for name, agents in (("waypoint_at_time", at_time & ~plan.final), ("final_at_time", at_time & plan.final)):
        if agents.any():
            objectives.append(G.Objective(name, weights["waypoint"], lambda p: G.waypoint_at_time(p.positions, t_goal, t_step),
                                          mask(agents), unedited=name == "final_at_time"))
    if done.any():
        zero = torch.zeros(n, dtype=torch.long)
        objectives.append(G.Objective("waypoint_stay", weights["waypoint"],
                                      lambda p: G.waypoint_stay(p.positions, p.speeds, t_goal, zero), mask(done)))
    if arrive.any():
        # guidance only: a sample that never arrives has no arrival speed, so filtering by it would prefer
        # missing the waypoint; the planner's stop (Stops) ends the samples that do arrive
        objectives.append(G.Objective("arrival_speed", weights["waypoint"],
                                      lambda p: G.speed_after_arrival(p.positions, p.speeds, t_goal, REACHED),
                                      mask(arrive), select=False))
    timed = walking & plan.timed
    t_route_steps = torch.tensor(ROUTE_STEPS)
    for name, weight, agents in (("route", weights["global_waypoint"], walking & ~timed),
                                 ("timed_route", weights["waypoint"], timed)):  # as firm as a timed waypoint
        if agents.any():
            objectives.append(G.Objective(name, weight, lambda p: G.waypoint_path(p.positions, t_route, t_route_steps, ROUTE_SLACK),
                                          mask(agents)))
    if g.agent_avoidance and n > 1:
        radii = torch.tensor(scene.radii(), dtype=torch.float32)
        # agents sent to one spot stand SPOT_MARGIN apart (the social distance would push all but a few
        # of them out of reach of it, or make the choice prefer samples that walk past it)
        cluster = np.full(n, -1) if cluster is None else cluster
        buffer = np.where((cluster[:, None] >= 0) & (cluster[:, None] == cluster[None]), SPOT_MARGIN, g.social_distance)
        objectives.append(G.agent_avoidance(weights["agent_avoidance"], radii, torch.tensor(buffer, dtype=torch.float32)))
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
    sampler = SamplerOptions(samples=int(o["samples"]), steps=int(o["steps"]), w=float(o["guidance_weight_cfg"]),
                             mode=str(o["guidance_mode"]), through_denoiser=bool(o["through_denoiser"]),
                             selection=str(o["selection"]), solver=o["solver"], eta=o["eta"],
                             guidance_scale=o["guidance_scale"], warm_steps=o["warm_steps"])
    sampler.check()  # bad values are refused before any planning, in one line naming the field
    return sampler


@dataclass
class _RunMemory:
    """What the plans of one run share: the scene's raster, the guidance's random generator (one stream over
    every replan, so a run is seeded as a whole), how many plans came before (each plan's sampling seed),
    the routes round obstacles and where each agent stands at the end of its route."""
    raster: maps.WorldRaster
    generator: torch.Generator
    walkable: G.WalkableMap
    routes: Routes
    spots: np.ndarray  # (N, 2)
    cluster: np.ndarray  # (N,) the shared spot each agent stands at (-1: its own)
    plans: int = 0
    previous: Optional[WarmStart] = None  # the last plan's samples (a replan's warm start)

    @classmethod
    def start(cls, scene: CrowdScene) -> "_RunMemory":
        raster = maps.WorldRaster.from_scene(scene)
        walkable = G.WalkableMap(raster)
        return cls(raster, torch.Generator().manual_seed(scene.seed), walkable, Routes(scene),
                   *stand_spots(scene, walkable))


class TracePlanner:
    """Guided TRACE sampling of every agent's next horizon (5.2 s at 10 Hz) from the loop's state.

    `options`: DEFAULTS' keys, plus "weights" (a weights file; or the `weights` argument), "value_fn" (a
    value-function guidance) and "halt_touching" (`_halt`). Each Plan's extras: the chosen sample per agent
    and every objective's loss per sample (`trace_chosen_sample` (N,), `trace_loss_<name>` (N, S))."""
    name = "trace"
    locked = None  # locked.LockedPaths: agents kept on given paths; guidance and the choice see those paths

    def __init__(self, weights: Optional[str | Path] = None, options: Optional[dict] = None):
        options = dict(options or {})
        weights = options.pop("weights", None) or weights
        self.value_fn = options.pop("value_fn", None)
        self.halt_touching = bool(options.pop("halt_touching", None))
        self.options = sampler_options(options)
        self.model, self.cfg = load_model(weights)
        self.schedule = Schedule.from_config(self.cfg.diffusion, min(self.options.steps, self.cfg.diffusion.steps))

    def plan(self, state: CrowdState, progress: Optional[Progress] = None) -> Plan:
        scene, model_cfg = state.scene, self.cfg.model
        dt, horizon = model_cfg.dt, model_cfg.horizon
        if abs(state.dt - dt) > 1e-9:
            raise ValueError(f"TRACE planner: the weights plan at {dt} s steps, the state is at {state.dt} s")
        memory = state.planner_state if isinstance(state.planner_state, _RunMemory) else _RunMemory.start(scene)
        tracks = Tracks.of(state, model_cfg.history_frames)
        extent = np.repeat(2 * scene.radii()[:, None], 2, 1)
        reached = state.next_waypoints()
        ctx = build_context(tracks, extent, memory.raster, model_cfg.history_frames, dt)
        guided = self.options.mode != "none"
        start, start_heading = tracks.points[:, -1], tracks.headings[:, -1]
        radii = scene.radii()
        aims = targets(scene, memory.routes, memory.spots, start, state.time, reached, horizon, dt, start_heading,
                       lambda p: memory.walkable.clearance(p) >= radii.max())
        objectives = scene_objectives(scene, memory.raster, aims, memory.generator, self.value_fn,
                                      len(self.schedule.timesteps), memory.cluster) if guided else []
        stops = Stops(aims, start, start_heading, tracks.speed, dt,
                      lambda i, p: memory.walkable.clearance(p) >= radii[i] - CLEAR_TOLERANCE)
        use_stops = scene.guidance.waypoints and guided
        finalise = stops if use_stops else None
        fixed = None
        if self.locked is not None:
            objectives, finalise = self.locked.pin_trace(state, horizon, objectives, finalise)
        elif use_stops:
            fixed = standing(aims, start, start_heading, horizon, dt)
        result = sample(self.model, self.schedule, ctx, objectives, self.options, seed=scene.seed * 1000 + memory.plans,
                        progress=progress, finalise=finalise, previous=memory.previous, now=state.time, fixed=fixed)
        if guided and scene.guidance.agent_avoidance and self.locked is None:
            off = result.losses.get("obstacle_avoidance")
            allowed = None if off is None else off <= off[np.arange(len(off)), result.chosen][:, None]
            # detours for kinematic plans only: with physics they cost contacts (eval system, 10 scenes per
            # setting, failed of 300: crowd 6 -> 12, terrain 17 -> 21, obstacles 24 -> 28; the demo's bodies
            # arrived closer, mean end 1.71 -> 1.27 m over 20 seeds; docs/results/system.md, session 14)
            result.chosen = separate(result.positions, sum(result.losses.values()), result.chosen, scene.radii(), allowed,
                                     executed_steps(scene.duration, state.time, dt, horizon), start=start,
                                     speeds=result.speeds, headings=result.headings, halt_touching=self.halt_touching,
                                     clearance=None if self.halt_touching else memory.walkable.clearance, dt=dt)
        pos, head = result.best()
        rows = np.arange(len(pos))
        speeds = result.speeds[rows, result.chosen]
        if guided and scene.guidance.obstacle_avoidance and (scene.obstacles or scene.walkable) and self.locked is None:
            executed = executed_steps(scene.duration, state.time, dt, horizon)
            for i in rows:
                if keep_out(pos[i], head[i], start[i], radii[i], memory.walkable, dt, executed):
                    speeds[i] = path_speeds(start[i], pos[i], dt)
        if use_stops:  # standing still from the step the stop holds an agent
            speeds = np.where(stops.held[rows, result.chosen][:, None] <= np.arange(horizon), 0.0, speeds)
        extras = {"trace_chosen_sample": result.chosen, **{f"trace_loss_{k}": v for k, v in result.losses.items()}}
        return Plan(positions=pos, headings=head, dt=dt, speeds=speeds, extras=extras,
                    planner_state=dataclasses.replace(memory, plans=memory.plans + 1,
                                                      previous=WarmStart(state.time, result.headings, result.speeds)))


def standing(plan: Targets, start: np.ndarray, heading: np.ndarray, horizon: int, dt: float) -> FixedPaths:
    """The agents standing at the end of their route within HOLD_RADIUS of their spot, on the path the stop
    edit gives every one of their samples (settling onto the spot from where they stand, then still): they
    need no sampling, and the others' guidance sees where they really stand (a fifth of the whole 20 s
    bench scene's samples, docs/results/trace_bench.md)."""
    agents = plan.done & (plan.wait < 0) & (np.linalg.norm(start - plan.goal, axis=1) < HOLD_RADIUS)
    rows = np.flatnonzero(agents)
    pos, head = np.repeat(start[rows, None], horizon, 1), np.repeat(heading[rows, None], horizon, 1)
    for r, i in enumerate(rows):
        settle(pos[r], head[r], start[i], heading[i], plan.goal[i], -1, dt)
    return FixedPaths(agents, pos, head, path_speeds(start[rows], pos, dt))


def path_speeds(start: np.ndarray, pos: np.ndarray, dt: float) -> np.ndarray:
    """(..., T) speeds along paths (..., T, 2) walked from `start` (..., 2)."""
    first = np.broadcast_to(start[..., None, :], pos.shape[:-2] + (1, 2))
    return np.linalg.norm(np.diff(np.concatenate([first, pos], -2), axis=-2), axis=-1) / dt


def executed_steps(duration: float, time: float, dt: float, horizon: int) -> int:
    """How many steps of a plan made at `time` the loop executes: to the scene's end where the plan reaches
    it (up to the whole horizon), else SEPARATE_STEPS (the exit flows' last collision was at step 30 of
    the plan at 12 s of 16, when only the first 20 steps were kept free of overlaps)."""
    left = int(round((duration - time) / dt))
    return left if left <= horizon else SEPARATE_STEPS


def separate(positions: np.ndarray, losses: np.ndarray, chosen: np.ndarray, radii: np.ndarray,
             allowed: Optional[np.ndarray] = None, steps: int = SEPARATE_STEPS, start: Optional[np.ndarray] = None,
             speeds: Optional[np.ndarray] = None, headings: Optional[np.ndarray] = None,
             halt_touching: bool = False, clearance: Optional[Callable[[np.ndarray], np.ndarray]] = None,
             dt: float = 0.1) -> np.ndarray:
    """The chosen samples (N,) changed where two chosen plans still overlap (centres closer than the two
    radii) in their first `steps`: one agent of the pair (the later, else the earlier) takes its
    lowest-loss sample (`losses` (N, S)) that overlaps no other chosen plan there, where it has one among
    the `allowed` (N, S) (the planner: no closer to obstacles than its choice); where neither has one and
    `start` (N, 2), `headings` and `clearance` (path (T, 2) -> metres to the nearest obstacle (T,)) are
    given, one of them steps aside round the others (`_detour`); else, with `start`, one of them yields:
    its chosen plan, in place in `positions` (and `speeds`), walked after a wait, at half speed or not at
    all (YIELDS), where that frees it; where nothing frees any pair (a jam), one agent takes what overlaps the others less (`_ease`), and pairs easing leaves deep in each
    other stop before they meet (`_halt`, with `headings` and `halt_touching`). The joint choice minimises
    a soft sum, in which a route or a timed waypoint can outweigh an overlap."""
    chosen = chosen.copy()
    near = positions[:, :, :steps]  # (N, S, steps, 2)
    rows = np.arange(len(chosen))
    need = radii[:, None] + radii[None]
    for _ in range(len(chosen)):
        plans = near[rows, chosen]  # (N, steps, 2)
        gap = np.linalg.norm(plans[:, None] - plans[None], axis=-1).min(-1) + np.eye(len(chosen)) * 1e9
        overlap = np.argwhere(np.triu(gap < need))
        if not len(overlap):
            break
        fixed = False
        for i, j in overlap:
            for k in (j, i):
                others = np.delete(rows, k)
                d = np.linalg.norm(near[k][:, None] - plans[others][None], axis=-1).min(-1)  # (S, N - 1)
                free = (d >= need[k, others]).all(-1) & (True if allowed is None else allowed[k])
                if free.any():
                    chosen[k] = int(np.flatnonzero(free)[np.argmin(losses[k][free])])
                    fixed = True
                    break
            if fixed:
                break
            fixed = (start is not None and headings is not None and clearance is not None
                     and any(_detour(positions, speeds, headings, chosen, start, k, need, steps, clearance, dt)
                             for k in (j, i)))
            fixed = fixed or (start is not None
                              and any(_yield(positions, speeds, chosen, start, k, need, steps) for k in (j, i)))
            if fixed:
                break
        # a jam (every agent's way out blocked by a third, as where two flows meet in a corridor): one agent
        # takes the sample or pace that overlaps the others least, where that is less than its plan does
        fixed = fixed or any(_ease(positions, speeds, losses, chosen, allowed, start, k, need, steps)
                             for i, j in overlap for k in (j, i))
        if not fixed:
            break
    if start is not None:
        _halt(positions, speeds, headings, chosen, start, need, steps, halt_touching)
    return chosen


def _halt(positions: np.ndarray, speeds: Optional[np.ndarray], headings: Optional[np.ndarray], chosen: np.ndarray,
          start: np.ndarray, need: np.ndarray, steps: int, touching: bool = False) -> None:
    """In place, the last resort after easing (which ends at a local minimum, some pairs' centres 0.2-0.4 m
    apart): the pair whose chosen plans first come within HALT_OVERLAP of touching (centres closer than
    the two radii less it) in their first `steps` both stop where they were the step before and stand
    for the rest of the plan; repeated (a walker running into one standing is stopped in turn) until no
    pair does, except pairs that start closer than touching, or with `touching` only those that start
    closer than the halt itself stops pairs (HALT_OVERLAP within touching).

    Halted pairs stand between the two: without `touching` such a pair is free to walk into the other on
    the next plan. Kinematic scenes leave it so, since halting those pairs too held the dense plaza's
    crossing flows still (bench/scenes/plaza_dense.json, seeds 0-2: 22 / 41 / 35 of 44 arrived instead of
    35 / 41 / 40, with 0 colliding pairs instead of 7 / 0 / 4). With physics, touching discs are touching
    bodies (discs widened to clearance.PHYSICS_CLEARANCE): the crowd setting of `eval system` failed 0.103
    of 300 bodies (10 scenes), every one by an agent contact, with the pairs' plans 0.2-0.7 m apart after
    starting at 1.0-1.1 m; with `touching` 0.043 (docs/results/system.md)."""
    n = len(chosen)
    rows = np.arange(n)
    limit = need - HALT_OVERLAP
    # pairs that start a plan closer than touching are left to easing: halting them too would hold two
    # agents facing each other still for good (the dense plaza: 41 -> 36 of 44 arrived)
    apart = np.linalg.norm(start[:, None] - start[None], axis=-1) >= (limit if touching else need)
    np.fill_diagonal(apart, False)
    for _ in range(2 * n):  # each pass stops an agent earlier than before: it ends
        plans = positions[rows, chosen, :steps]
        close = (np.linalg.norm(plans[:, None] - plans[None], axis=-1) < limit[..., None]) & apart[..., None]
        hits = np.argwhere(close)
        if not len(hits):
            return
        i, j, k = hits[np.argmin(hits[:, 2])]
        for a in (i, j):
            path = positions[a, chosen[a]]
            path[k:] = path[k - 1] if k else start[a]
            if speeds is not None:
                speeds[a, chosen[a], k:] = 0.0
            if headings is not None and k:
                headings[a, chosen[a], k:] = headings[a, chosen[a], k - 1]


def _slowed(path: np.ndarray, start: np.ndarray, pace: float, wait: int = 0) -> np.ndarray:
    """A plan's path (T, 2) walked from `start` at `pace` times its speed after standing `wait` steps."""
    path = np.concatenate([start[None], path])
    at = np.maximum(pace * (np.arange(1, len(path)) - wait), 0)
    return np.stack([np.interp(at, np.arange(len(path)), path[:, d]) for d in range(2)], -1)


def _take_yield(positions: np.ndarray, speeds: Optional[np.ndarray], chosen: np.ndarray, k: int, path: np.ndarray,
                pace: float, wait: int) -> None:
    """In place: agent k's chosen plan becomes `path` (`_slowed` by pace, wait), its speeds likewise."""
    positions[k, chosen[k]] = path
    if speeds is not None:
        old = speeds[k, chosen[k]].copy()
        t = np.arange(len(old))
        speeds[k, chosen[k]] = np.where(t < wait, 0.0, pace * old[np.clip(np.floor(pace * (t - wait)).astype(int), 0, len(old) - 1)])


def _detour(positions: np.ndarray, speeds: Optional[np.ndarray], headings: np.ndarray, chosen: np.ndarray,
            start: np.ndarray, k: int, need: np.ndarray, steps: int, clearance: Callable, dt: float) -> bool:
    """In place, agent k's chosen plan bent round the chosen plans it overlaps in its first `steps`: at the
    deepest overlap out to touching plus DETOUR_MARGIN (`bend`, within its sideways-speed limit), up to
    DETOUR_BENDS times, where that clears them all without taking it closer to an obstacle than its disc
    plus DETOUR_MARGIN (or than the plan was); False where it does not, and for an agent standing in the
    plan. So a walker steps round one in its way where none of its samples does, instead of waiting or
    stopping (the dense plaza's crossing flows stopped each other in its middle: bench/scenes/plaza_dense.json,
    seed 0, 35 -> 42 of 44 arrived, 7 -> 1 colliding pairs; docs/results/trace_authored.md, session 14)."""
    pos, head = positions[k, chosen[k]].copy(), headings[k, chosen[k]].copy()
    if np.linalg.norm(pos[steps - 1] - start[k]) < DETOUR_WALKING:  # standing (at its spot, waiting): stays
        return False
    others = np.delete(np.arange(len(chosen)), k)
    theirs, room = positions[others, chosen[others], :steps], need[k, others]
    safe = np.minimum(clearance(pos), need[k, k] / 2 + DETOUR_MARGIN)
    depth = lambda: room[:, None] - np.linalg.norm(pos[None, :steps] - theirs, axis=-1)  # (N - 1, steps)
    for _ in range(DETOUR_BENDS):
        short = depth()
        if (short <= 0).all():
            break
        o, m = np.unravel_index(np.argmax(short), short.shape)
        away = pos[m] - theirs[o, m]
        if np.linalg.norm(away) < 1e-6:  # on the other's centre: to the walker's left
            step = pos[m] - (pos[m - 1] if m else start[k])
            away = np.array([-step[1], step[0]]) if np.linalg.norm(step) > 1e-9 else np.array([1.0, 0.0])
        target = theirs[o, m] + away / np.linalg.norm(away) * (room[o] + DETOUR_MARGIN)
        if not bend(pos, head, start[k], float(head[0]), target, int(m), dt):  # too far to bend in time
            return False
    if (depth() > 0).any() or (clearance(pos) < safe).any():
        return False
    positions[k, chosen[k]], headings[k, chosen[k]] = pos, head
    if speeds is not None:
        speeds[k, chosen[k]] = path_speeds(start[k], pos, dt)
    return True


def keep_out(pos: np.ndarray, head: np.ndarray, start: np.ndarray, radius: float, walkable: "G.WalkableMap",
             dt: float, steps: int) -> bool:
    """In place, a chosen plan kept out of obstacles: `off_obstacles`, then `stop_short` on what that
    leaves (a bend out of one box can still cross a thin wall). Returns whether the plan changed."""
    bent = off_obstacles(pos, head, start, radius, walkable, dt)
    return stop_short(pos, head, start, radius, walkable, dt, steps) or bent


def off_obstacles(pos: np.ndarray, head: np.ndarray, start: np.ndarray, radius: float, walkable: "G.WalkableMap",
                  dt: float) -> bool:
    """In place, a chosen plan (T, 2) / (T,) that comes closer than its disc `radius` to an obstacle bent out
    of it: at the closest step, sideways towards more room, to the disc plus DETOUR_MARGIN (`bend`, within
    its sideways-speed limit), up to OBSTACLE_BENDS times; kept where that leaves it further from the
    obstacles at its closest than it was, and reported. Obstacle guidance is soft: in eval system's obstacle
    setting the bodies that touched a box had followed plans that passed its side 0.1-0.25 m off, inside
    their 0.3 m bodies (0.55 m planned). An obstacle across the path (more room only behind or ahead) is
    not bent round: a push along the path would walk it backwards (`stop_short` stops it instead).

    Tried and not kept (eval system obstacles, trace_all, 10 scenes): the same with the depth inside an
    obstacle in the clearance, 12 bends, and kept wherever the summed shortfall fell: 12 failed of 300
    against 5-6."""
    work, work_head = pos.copy(), head.copy()
    before = float(walkable.clearance(work).min())
    if before >= radius - CLEAR_TOLERANCE:
        return False
    for _ in range(OBSTACLE_BENDS):
        room = walkable.clearance(work)
        m = int(np.argmin(room))
        if room[m] >= radius - CLEAR_TOLERANCE:
            break
        along = work[min(m + 1, len(work) - 1)] - (work[m - 1] if m else start)
        along = along / max(float(np.linalg.norm(along)), 1e-9)
        way = walkable.outward(work[m][None])[0]
        side = way - (way @ along) * along
        if np.linalg.norm(side) < OBSTACLE_SIDEWAYS:
            break
        gap = radius + DETOUR_MARGIN - float(walkable.signed_clearance(work[m]))  # inside: plus the depth
        target = work[m] + side / np.linalg.norm(side) * gap
        if not bend(work, work_head, start, float(work_head[0]), target, m, dt):
            break
    if float(walkable.clearance(work).min()) <= before:
        return False
    pos[:], head[:] = work, work_head
    return True


def stop_short(pos: np.ndarray, head: np.ndarray, start: np.ndarray, radius: float, walkable: "G.WalkableMap",
               dt: float, steps: int) -> bool:
    """In place, a chosen plan (T, 2) / (T,) whose centre comes within STOP_SHORT_DEPTH of an obstacle (or
    into it) within its first `steps` (a plan through a thin wall, which `off_obstacles` cannot bend) stops
    at its last step clear by its disc before that (where none is, at its roomiest step before it: an agent
    walking along a wall), settling there over STOP_SHORT_STEPS steps (`settle`), and stands (where the
    first step goes in, where it stands); the next plans try again. False where it does not go in, or
    starts that close."""
    room = walkable.signed_clearance(np.concatenate([start[None], pos[:steps]]))  # the start, then the steps
    inside = np.flatnonzero(room < STOP_SHORT_DEPTH)
    if not len(inside) or inside[0] == 0:
        return False
    clear = np.flatnonzero(room[:inside[0]] >= radius - CLEAR_TOLERANCE)
    j = (int(clear[-1]) if len(clear) else int(np.argmax(room[:inside[0]]))) - 1  # a step of pos; -1: the start
    target = start.copy() if j < 0 else pos[j].copy()
    settle(pos, head, start, float(head[0]), target, j - STOP_SHORT_STEPS if j >= STOP_SHORT_STEPS else -1, dt)
    return True


def _yield(positions: np.ndarray, speeds: Optional[np.ndarray], chosen: np.ndarray, start: np.ndarray, k: int,
           need: np.ndarray, steps: int) -> bool:
    """Agent k's chosen plan walked after a wait or slower (YIELDS, in place) where that keeps its first
    `steps` clear of every other chosen plan; False where none does."""
    others = np.delete(np.arange(len(chosen)), k)
    for pace, wait in YIELDS:
        slow = _slowed(positions[k, chosen[k]], start[k], pace, wait)
        gap = np.linalg.norm(slow[None, :steps] - positions[others, chosen[others], :steps], axis=-1).min(-1)
        if (gap >= need[k, others]).all():
            _take_yield(positions, speeds, chosen, k, slow, pace, wait)
            return True
    return False


def _ease(positions: np.ndarray, speeds: Optional[np.ndarray], losses: np.ndarray, chosen: np.ndarray,
          allowed: Optional[np.ndarray], start: Optional[np.ndarray], k: int, need: np.ndarray, steps: int) -> bool:
    """Agent k's sample (among the `allowed`) or yield (YIELDS, in place, where `start` is given) whose
    first `steps` overlap the other chosen plans least (summed depth below the two radii), taken where
    that is less than its chosen plan's; False where none is. Every step lowers the pairs' total depth,
    so `separate` ends."""
    others = np.delete(np.arange(len(chosen)), k)
    theirs = positions[others, chosen[others], :steps]
    depth = lambda paths: np.maximum(need[k, others] - np.linalg.norm(
        paths[:, None, :steps] - theirs[None], axis=-1).min(-1), 0).sum(-1)
    now = depth(positions[k, chosen[k]][None])[0]
    samples = np.where(True if allowed is None else allowed[k], depth(positions[k]), np.inf)
    slow = np.stack([_slowed(positions[k, chosen[k]], start[k], pace, wait) for pace, wait in YIELDS]) if start is not None else None
    paces = depth(slow) if slow is not None else np.full(len(YIELDS), np.inf)
    if min(samples.min(), paces.min()) > now - DEPTH_GAIN:
        return False
    if samples.min() <= paces.min():
        chosen[k] = int(np.flatnonzero(samples == samples.min())[np.argmin(losses[k][samples == samples.min()])])
    else:
        best = int(np.argmin(paces))
        _take_yield(positions, speeds, chosen, k, slow[best], *YIELDS[best])
    return True


class Stops:
    """The sampler's `finalise` hook: every sample of every agent edited the way it will be executed, before
    the samples are scored and chosen (so the choice, and the other agents' avoidance in it, sees where
    agents really go; `edit_path`). `held` (N, S): the first standing step at the end of the route of each
    sample (T where it does not stop there)."""

    def __init__(self, plan: Targets, start: np.ndarray, start_heading: np.ndarray, start_speed: np.ndarray,
                 dt: float, clear: Callable[[int, np.ndarray], np.ndarray]):
        self.plan, self.start, self.start_heading, self.start_speed = plan, start, start_heading, start_speed
        self.dt, self.clear = dt, clear
        self.held: Optional[np.ndarray] = None

    def __call__(self, plans: G.Plans) -> G.Plans:
        pos, head = plans.positions.numpy().copy(), plans.headings.numpy().copy()
        original = pos.copy()
        n, s = head.shape[:2]
        self.held = np.array([[edit_path(self.plan, i, self.start[i], self.start_heading[i], self.start_speed[i],
                                         pos[i, k], head[i, k], self.dt, lambda p, i=i: self.clear(i, p))
                               for k in range(s)]
                              for i in range(n)]).reshape(n, s)
        changed = ~np.all(pos == original, axis=(-1, -2))  # (N, S)
        speeds = plans.speeds.numpy().copy()
        if changed.any():
            speeds = np.where(changed[..., None], path_speeds(self.start[:, None], pos, self.dt), speeds)
        as_tensor = lambda a: torch.as_tensor(a, dtype=plans.positions.dtype)
        return G.Plans(positions=as_tensor(pos), headings=as_tensor(head), speeds=as_tensor(speeds),
                       start=plans.start, dt=plans.dt)


def edit_path(plan: Targets, i: int, start: np.ndarray, heading: float, speed: float, pos: np.ndarray,
              head: np.ndarray, dt: float, clear: Callable[[np.ndarray], np.ndarray]) -> int:
    """In place, agent i's sampled path (T, 2) / (T,) as it will be executed (guidance is soft: with the
    bundled weights and 10 steps plans hover 0.5-0.8 m off a waypoint):
    - facing away from its route: `turn_round` first (the model, fed a history walking away, only hovers);
    - waiting at a timed waypoint: settle onto it and stand until its step, then the sample from there;
    - heading for the end of its route: `settle` onto its stand spot;
    - passing an intermediate waypoint (at its closest approach) or a timed one (at its step) within
      SNAP_RADIUS: `bend` through it, so that it counts as reached and the route moves on.
    Returns the first standing step at the end of the route (T where it does not stop there)."""
    horizon = len(pos)
    if plan.target[i] < 0:
        return horizon
    if plan.turn[i]:
        turn_round(pos, head, start, heading, speed, plan.turn[i], dt)
    if plan.wait[i] >= 0:
        stand = min(int(plan.wait[i]) + 1, horizon)
        walk, walk_head = pos[:horizon - stand] - start, head[:horizon - stand].copy()
        gap = float(np.linalg.norm(plan.wait_at[i] - start))
        settle(pos, head, start, heading, plan.wait_at[i], -1, dt, max(SETTLE_SPEED, 2 * gap / (stand * dt)))
        pos[stand:], head[stand:] = plan.wait_at[i] + walk, walk_head
        return horizon
    if plan.final[i]:
        goal = plan.goal[i]
        if np.linalg.norm(start - goal) < HOLD_RADIUS:
            return settle(pos, head, start, heading, goal, -1, dt)
        d = np.linalg.norm(pos - goal, axis=-1)
        if (d < HOLD_RADIUS).any():
            return settle(pos, head, start, heading, goal, int(np.flatnonzero(d < HOLD_RADIUS)[0]), dt)
        k = int(d.argmin())
        if d[k] < PASS_RADIUS and d[k:].max() > d[k] + PASS_AWAY:  # passing by: turn in to the spot
            return _unless_blocked(lambda: settle(pos, head, start, heading, goal, k, dt, plan.speed[i]),
                                   pos, head, clear, horizon)
    elif plan.step[i] >= 0:
        _unless_blocked(lambda: bend(pos, head, start, heading, plan.goal[i], int(plan.step[i]), dt), pos, head, clear, None)
    elif plan.reach[i]:
        k = int(np.linalg.norm(pos - plan.goal[i], axis=-1).argmin())
        _unless_blocked(lambda: bend(pos, head, start, heading, plan.goal[i], k, dt), pos, head, clear, None)
    return horizon


def _unless_blocked(edit: Callable, pos: np.ndarray, head: np.ndarray, clear: Callable, undone):
    """Run an in-place path edit; undo it (returning `undone`) where it takes the path into an obstacle
    that the sampled path kept clear of (a bend or a turn-in through a wall or round a corner)."""
    before, before_head, was_clear = pos.copy(), head.copy(), clear(pos)
    out = edit()
    if (was_clear & ~clear(pos)).any():
        pos[:], head[:] = before, before_head
        return undone
    return out


def _blocked_ahead(start: np.ndarray, heading: float, clear: Callable[[np.ndarray], np.ndarray]) -> bool:
    """Whether walking straight on from `start` along `heading` leaves the clear area within BLOCKED_AHEAD."""
    ahead = start + np.linspace(0.1, BLOCKED_AHEAD, 15)[:, None] * np.array([math.cos(heading), math.sin(heading)])
    return not bool(np.all(clear(ahead)))


def turn_round(pos: np.ndarray, head: np.ndarray, start: np.ndarray, heading: float, speed: float, angle: float,
               dt: float = 0.1) -> None:
    """In place: stop (at STOP_DECELERATION from `speed` along `heading`), turn by `angle` standing (at
    TURN_RATE), then walk the sampled path turned by `angle` about its start and moved to where it stopped."""
    horizon = len(pos)
    speed = max(float(speed), 0.0)  # a start speed signed along the heading (walking backwards) stops at once
    v0 = speed * np.array([math.cos(heading), math.sin(heading)])
    stop = math.ceil(speed / STOP_DECELERATION / dt)
    turn = math.ceil(abs(angle) / TURN_RATE / dt)
    c, s = math.cos(angle), math.sin(angle)
    walk = (pos - start) @ np.array([[c, s], [-s, c]])  # the sample turned about its start
    walk_head = head + angle
    t = np.arange(1, stop + 1) * dt
    braking = start + v0 * (t * (1 - t / (2 * stop * dt)))[:, None] if stop else np.zeros((0, 2))
    stand = start + v0 * stop * dt / 2
    spin = heading + angle * np.minimum(np.arange(1, turn + 1) / turn, 1)
    path = np.concatenate([braking, np.repeat(stand[None], turn, 0), stand + walk])[:horizon]
    pos[:] = path
    head[:] = np.concatenate([np.full(stop, heading), spin, walk_head])[:horizon]


def settle(pos: np.ndarray, head: np.ndarray, start: np.ndarray, heading: float, target: np.ndarray, k: int,
           dt: float = 0.1, min_speed: float = SETTLE_SPEED) -> int:
    """In place: from step k (-1: from the start, at rest) the path settles onto `target` along a cubic
    Hermite curve from the velocity at k to rest, lasting 2 gap / speed (constant deceleration along the
    line to it, so no overshoot; speeds below `min_speed` count as `min_speed`: a slow plan turning in
    from metres away walks there), heading frozen, then stands still. Returns the first standing step."""
    horizon = len(pos)
    p0, h0 = (start, heading) if k < 0 else (pos[k].copy(), head[k])
    v0 = np.zeros(2) if k < 0 else (p0 - (pos[k - 1] if k > 0 else start)) / dt
    gap = float(np.linalg.norm(target - p0))
    duration = max(2 * gap / max(float(np.linalg.norm(v0)), min_speed), dt)
    m = math.ceil(duration / dt)
    u = np.clip(np.arange(1, horizon - k) / m, 0, 1)[:, None]
    h10, h01 = u * (1 - u) ** 2, u * u * (3 - 2 * u)
    pos[k + 1:] = p0 + (target - p0) * h01 + (m * dt) * v0 * h10
    head[k + 1:] = h0
    return min(horizon, k + 1 + m)


def bend(pos: np.ndarray, head: np.ndarray, start: np.ndarray, heading: float, target: np.ndarray, k: int,
         dt: float = 0.1) -> bool:
    """In place: shift the path smoothly so that step k lies on `target` (the shift eases in from the start
    and fades out over BEND_FADE steps after k), where the miss is within SNAP_RADIUS and needs no more
    than MAX_BEND m/s of sideways speed (a larger one is left to the next plans); headings follow the motion.
    Returns whether it bent."""
    miss = target - pos[k]
    if np.linalg.norm(miss) > min(SNAP_RADIUS, MAX_BEND * (k + 1) * dt):
        return False
    t = np.arange(len(pos))
    smooth = lambda u: np.clip(u, 0, 1) ** 2 * (3 - 2 * np.clip(u, 0, 1))
    weight = np.where(t <= k, smooth((t + 1) / (k + 1)), 1 - smooth((t - k) / BEND_FADE))
    pos += weight[:, None] * miss
    step = np.diff(np.concatenate([start[None], pos]), axis=0)
    last = heading
    for j, (dx, dy) in enumerate(step):
        if math.hypot(dx, dy) > MOVING:
            last = math.atan2(dy, dx)
        head[j] = last
    return True
