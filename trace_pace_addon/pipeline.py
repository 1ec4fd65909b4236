"""The engine end to end: CrowdScene -> plan -> (motion) -> CrowdResult, with one progress channel.

Stages are imported lazily so that asking for the ORCA planner never loads torch, and a missing
optional stage fails with a message that says which one.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Optional

import numpy as np

from .clearance import PHYSICS_CLEARANCE, WithClearance
from .errors import UNREADABLE, PipelineError, unreadable_asset  # noqa: F401  (re-exported for callers)
from .progress import Progress, ensure
from .result import MOTION_KEYS, OPTIONAL_MOTION_KEYS, CrowdResult
from .scene import CrowdScene
from .speed_cap import WithSpeedCap, capped_paths, check_cap, tracker_speed_cap

PLANNERS = ("orca", "trace")
MOTIONS = ("none", "kinematic", "physics")
REPLAN_HORIZON = 5.2  # seconds an ORCA plan looks ahead when it replans from simulated states
REPLAN_EVERY = 2.0


def make_planner(planner: str = "orca", planner_options: Optional[dict] = None, replanning: bool = False):
    """The loop planner called `planner`, with its options (see trace.planner.DEFAULTS). ORCA plans the
    rest of the scene in one go unless `replanning` (then 5.2 s horizons, like TRACE)."""
    options = dict(planner_options or {})
    if planner == "orca":
        if options:
            raise PipelineError(f"the ORCA planner takes no options, got {', '.join(sorted(options))}")
        from .orca import OrcaPlanner
        return OrcaPlanner(horizon=REPLAN_HORIZON if replanning else None)
    if planner == "trace":
        from .trace.planner import TracePlanner, load_model
        load_model(options.get("weights"))  # damaged or missing weights are refused here, before any work
        return TracePlanner(options=options)
    raise PipelineError(f"planner: unknown planner {planner!r} (choose from {', '.join(PLANNERS)})")


def plan(scene: CrowdScene, planner: str = "orca", progress: Optional[Progress] = None,
         planner_options: Optional[dict] = None) -> CrowdResult:
    """Every agent's path, planned and replanned every 2 s by the replanning loop and executed as planned
    (ORCA plans the whole scene in one go: a reactive simulator needs no replanning on its own plans)."""
    from .loop import run
    from .plan_follower import PlanFollower

    progress = ensure(progress)
    result = run(scene, make_planner(planner, planner_options), PlanFollower(), progress=progress)
    progress.report(1.0, "planned")
    return result


def animate(scene: CrowdScene, result: Optional[CrowdResult] = None, motion: str = "kinematic",
            progress: Optional[Progress] = None, policy: Optional[str] = None, planner: str = "trace",
            planner_options: Optional[dict] = None, clearance: float = PHYSICS_CLEARANCE,
            speed_cap: Optional[float] = None) -> CrowdResult:
    """Full-body motion: kinematic (motion matching) or physics (PACER-style humanoids in MuJoCo; `policy` =
    tracker weights, default assets/pace/tracker.pt).

    With a `result`, its plans are given motion as they are (open loop; physics retimes them first to
    `speed_cap`, see physics_speed_cap). Without one, the scene is planned with `planner`; physics then runs
    the closed loop: plan 5.2 s, simulate 2 s, replan from the simulated states, until the scene's
    duration, planning with discs of at least `clearance` (see run_pipeline).
    """
    progress = ensure(progress)
    if motion not in MOTIONS:
        raise PipelineError(f"motion: unknown motion {motion!r} (choose from {', '.join(MOTIONS)})")
    if result is None:
        return run_pipeline(scene, planner, motion, progress, planner_options, policy, clearance, speed_cap)
    if motion == "none":
        return result
    from .motion.body import BodyShape
    from .terrain import Heightfield

    heightfield = Heightfield.from_terrain(scene.terrain) if scene.terrain is not None else None
    shapes = [BodyShape.from_height_gender(a.body.height, a.body.gender) for a in scene.agents]
    if motion == "kinematic":
        from .motion.kinematic import animate as animate_kinematic
        result.motion = animate_kinematic(result.plan_positions, result.plan_headings, result.plan_dt, shapes,
                                          height_at=heightfield.height_at if heightfield else None, fps=scene.fps,
                                          seed=scene.seed, progress=progress)
    else:
        from .pace.follow import follow_plans, obstacles_from_scene
        cap = physics_speed_cap(speed_cap, policy)
        if cap:  # the open loop follows the plans as retimed: they are what the bodies were asked to walk
            result.plan_positions, result.plan_headings, capped = capped_paths(
                result.plan_positions, result.plan_headings, result.plan_dt, cap)
            result.extras.update(capped)
        out = follow_plans(result.plan_positions, result.plan_headings, result.plan_dt, shapes, heightfield,
                           obstacles_from_scene(scene), fps=scene.fps, seed=scene.seed, policy_path=policy,
                           progress=progress)
        result.extras.update(out["extras"])
        result.motion = {k: out[k] for k in MOTION_KEYS + OPTIONAL_MOTION_KEYS}
    result.validate()
    return result


def run_pipeline(scene: CrowdScene, planner: str = "orca", motion: Optional[str] = None,
                 progress: Optional[Progress] = None, planner_options: Optional[dict] = None,
                 policy: Optional[str] = None, clearance: float = PHYSICS_CLEARANCE,
                 speed_cap: Optional[float] = None) -> CrowdResult:
    """Plan every agent of `scene`, then (optionally) give each plan full-body motion; physics runs the
    closed loop (the planner replans every 2 s from the simulated bodies), planning with every agent's
    disc widened to `clearance` (clearance.py; 0 = the scene's own radii) and every plan retimed to at
    most `speed_cap` m/s (speed_cap.py; None = the tracker's training speed, 0 = no cap). TRACE in the
    closed loop over terrain is also guided by the tracker's task value (pace/value.py; `planner_options`
    "value_guidance": False / True turns it off / on anywhere in the closed loop, see with_value_guidance)."""
    progress = ensure(progress)
    motion = motion or "none"
    if motion not in MOTIONS:
        raise PipelineError(f"motion: unknown motion {motion!r} (choose from {', '.join(MOTIONS)})")
    if not 0.0 <= clearance <= 1.0:  # before any work
        raise PipelineError(f"clearance: {clearance:g} m is outside 0-1 m (0 = plan with the scene's own agent radii)")
    cap = physics_speed_cap(speed_cap, policy) if motion == "physics" else 0.0
    options = with_value_guidance(scene, planner, motion, planner_options)
    if motion == "physics" and planner == "trace":  # touching discs are touching bodies (trace/planner.py `_halt`)
        options.setdefault("halt_touching", True)
    planner_options = options or None
    if motion == "physics":
        from .loop import run
        from .pace.follow import PhysicsFollower

        follower = PhysicsFollower(scene, policy_path=policy)
        loop_planner = make_planner(planner, planner_options, replanning=True)
        if cap:
            loop_planner = WithSpeedCap(loop_planner, cap, REPLAN_EVERY)
        loop_planner = WithClearance(loop_planner, scene, clearance)
        result = run(scene, loop_planner, follower, REPLAN_EVERY, progress=progress)
        result.extras.update(follower.extras())
        if cap:
            result.extras["speed_cap"] = np.float32(cap)
        if "value_fn" in options:
            result.extras["value_guidance"] = np.bool_(True)  # the summary says so (pace/follow.py)
        result.validate()
        progress.report(1.0, "done")
        return result
    plan_share = 0.6 if motion != "none" else 1.0
    result = plan(scene, planner, progress.sub(0.0, plan_share), planner_options)
    result = animate(scene, result, motion, progress.sub(plan_share, 1.0, f"{motion} motion: "), policy=policy)
    progress.report(1.0, "done")
    return result


def with_value_guidance(scene: CrowdScene, planner: str, motion: str, planner_options: Optional[dict]) -> dict:
    """The planner's options with their "value_guidance" made into TRACE's `value_fn`, the tracker's task
    value (pace/value.py); a `value_fn` given as such is kept. PipelineError where it is asked for anywhere
    but TRACE's closed loop with physics.

    None (the default) turns it on there for a scene with terrain: over 10 scenes per setting the bundled
    value (it reads the ground and the other agents) failed 17 bodies of 300 on terrain against 28 without
    it, and 14 against 6 in the flat crowd; a value that also reads obstacles does best in the crowd (2)
    but gives back the terrain gain (23); docs/results/system.md, sessions 13 and 15."""
    options = dict(planner_options or {})
    wanted = options.pop("value_guidance", None)
    if "value_fn" in options:  # a value function given as such (the evaluations' own)
        return options
    closed_loop_trace = motion == "physics" and planner == "trace"
    if not ((closed_loop_trace and scene.terrain is not None) if wanted is None else wanted):
        return options
    if not closed_loop_trace:
        raise PipelineError("value guidance: needs --planner trace and --motion physics (it is the physics "
                            "tracker's value of TRACE's plans)")
    from .pace.value import DEFAULT_VALUE, ValueGuidance
    from .terrain import Heightfield
    if not DEFAULT_VALUE.is_file():
        raise PipelineError(f"value guidance: {DEFAULT_VALUE} not found (make it with `python -m "
                            "trace_pace_addon train pace-value --out assets/pace/value.pt`)")
    options["value_fn"] = ValueGuidance(DEFAULT_VALUE, Heightfield.from_terrain(scene.terrain)
                                        if scene.terrain is not None else None, [o.polygon for o in scene.obstacles])
    return options


def physics_speed_cap(speed_cap: Optional[float], policy: Optional[str] = None) -> float:
    """The speed (m/s) physics plans are retimed to: `speed_cap`, or with None the tracker's training top
    speed (its file's recorded max_speed; speed_cap.py); 0 = no cap. PipelineError naming a bad value."""
    if speed_cap is None:
        return tracker_speed_cap(policy)
    try:
        return check_cap(speed_cap)
    except ValueError as e:
        raise PipelineError(str(e)) from None


def check_usd_path(path: str | Path) -> Path:
    path = Path(path)
    if path.suffix not in (".usd", ".usda", ".usdc"):
        raise PipelineError(f"USD path {str(path)!r} must end in .usd, .usda or .usdc")
    return path


def write_usd(result: CrowdResult, path: str | Path, instanced: bool = False,
              progress: Optional[Progress] = None) -> Path:
    """Write the crowd as UsdSkel, atomically: into a temporary file beside `path` (same suffix), renamed
    over `path` only once it is complete, so a failure or a kill leaves an earlier export as it was."""
    from .result import OutputError, atomic_output

    if not result.has_motion:
        raise PipelineError("USD export needs motion: run with a motion stage (e.g. --motion kinematic)")
    path = check_usd_path(path)
    from .usd_writer import write_crowd_usd
    from pxr import Tf
    with atomic_output(path, "USD file") as tmp:
        try:
            write_crowd_usd(str(tmp), result.motion, result.agent_ids, instanced=instanced, progress=progress)
        except Tf.ErrorException as e:  # USD's writer failing (a full disk): its first reason, not its C++ trace
            reason = re.search(r" : '([^'\n]+)'", str(e))
            raise OutputError(f"USD file {str(path)!r}: cannot write it ({reason.group(1) if reason else 'USD error'})") from None
    return path


def default_scene() -> CrowdScene:
    """The built-in demo: two streams crossing a plaza between obstacles on a gentle ramp, one social group,
    timed goals."""
    rng = np.random.default_rng(7)
    agents = []
    for i in range(6):  # walking east
        y = -3.0 + 1.2 * i + rng.uniform(-0.2, 0.2)
        agents.append({"id": f"east_{i}", "position": [-8.0, y], "heading": 0.0,
                       "speed": float(rng.uniform(1.1, 1.5)),
                       "waypoints": [{"position": [8.0, y + rng.uniform(-1, 1)], "time": None}],
                       "body": {"height": float(rng.uniform(1.6, 1.9)), "gender": "female" if i % 2 else "male"}})
    for i in range(4):  # walking north
        x = -2.4 + 1.6 * i
        agents.append({"id": f"north_{i}", "position": [x, -9.0], "heading": np.pi / 2,
                       "speed": float(rng.uniform(1.0, 1.4)),
                       "waypoints": [{"position": [x + 0.5, 0.0 + 6.0], "time": 9.0}],
                       "body": {"height": float(rng.uniform(1.55, 1.85)), "gender": "neutral"}})
    obstacles = [
        {"polygon": [[2.0, -1.0], [3.5, -1.0], [3.5, 1.0], [2.0, 1.0]], "height": 1.0},  # planter in the stream
        {"polygon": [[3.0, -6.5], [5.0, -6.5], [4.0, -4.8]], "height": 2.5},  # kiosk
        {"polygon": [[4.5, 3.5], [6.5, 3.5], [6.5, 5.0], [4.5, 5.0]], "height": 0.8},  # bench
    ]
    # A gentle ramp (6 %) up the east side of the plaza, 1 m cells over the whole scene.
    xs = np.arange(-12.0, 13.0)
    ramp = [[float(0.06 * max(0.0, min(x, 10.0))) for x in xs] for _ in xs]
    return CrowdScene.from_dict({
        "version": 1, "duration": 12.0, "fps": 30, "seed": 0, "agents": agents,
        "terrain": {"heights": ramp, "origin": [-12.0, -12.0], "cell": 1.0},
        "groups": [["east_2", "east_3"]], "obstacles": obstacles,
        "guidance": {"social_distance": 0.2},
    })
