"""The physics evaluations in the paper's Table 3 settings: `python -m trace_pace_addon eval pacer` (plans
followed open loop) and `eval system` (the closed loop, with and without value guidance; see `run_system`).

Settings (30 characters with random bodies, 10 s rollouts):
- terrain: procedural terrain (slopes, stairs, rough and uneven ground, blocks; pace/terrains.py), no obstacles;
- obstacles: flat ground with large box obstacles;
- crowd: flat ground, 30 agents crossing a 12 m square.
Rows: the plans followed: "procedural" (PACER's own random training paths, blind to obstacles and other
agents), "orca" (the ORCA baseline's plans), "trace" (TRACE with the scene's guidance: waypoints, obstacle
and agent avoidance), each by physics; and "orca, kinematic" (motion matching on the ORCA plans) as the
reference for the style measures.
Columns: fail rate (fell, or pelvis 0.5 m off its reference, or touched an obstacle or another agent: the
paper's definition, with its parts), following error (mean pelvis distance from the plan, m), foot skating
(mean horizontal speed of a foot in contact, cm per 30 Hz frame), joint-speed distance to the mocap set
(mean over joints of |mean angular speed - mocap's|, rad/s), root assist (N). PACER's discriminator reward
needs the AMP stage, which is not trained yet: its column says so.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from ..motion.database import load_database
from ..motion.kinematic import animate
from ..motion.skeleton import quat_conj, quat_mul, quat_to_axis_angle
from ..result import CrowdResult
from ..scene import CrowdScene
from ..terrain import Heightfield
from .follow import EVENT_KINDS, follow_plans
from .reference import random_paths, random_shapes
from .terrains import training_terrain
from .world import Obstacle3D

SETTINGS = ("terrain", "obstacles", "crowd")
PLANS = ("procedural", "orca", "trace")
PAPER = {  # Table 3 (fail rate, following error, discriminator reward); TRACE rows are the guided ones
    ("terrain", "procedural"): (0.133, 0.680, 1.950), ("terrain", "trace"): (0.107, 0.111, 2.113),
    ("obstacles", "procedural"): (0.307, 0.948, 2.278), ("obstacles", "trace"): (0.063, 0.089, 2.521),
    ("crowd", "procedural"): (0.127, 0.371, 2.320), ("crowd", "trace"): (0.013, 0.071, 2.402),
}
FOOT_JOINTS = (7, 8, 10, 11)  # ankles, toes


@dataclass
class PacerEvalOptions:
    agents: int = 30
    seconds: float = 10.0
    scenes: int = 2
    seed: int = 0
    settings: tuple = SETTINGS
    plans: tuple = PLANS
    policy: Optional[str] = None
    trace_options: dict = field(default_factory=dict)


@dataclass
class Setting:
    scene: CrowdScene
    heightfield: Optional[Heightfield]
    obstacles: list


def _boxes(rng, count, half):
    boxes = []
    while len(boxes) < count:
        c = rng.uniform(-half + 4, half - 4, 2)
        w, h = rng.uniform(2.0, 5.0, 2)
        if all(np.abs(c - b[0]).max() > 5.5 for b in boxes):
            boxes.append((c, (w, h)))
    return [[[c[0] - w / 2, c[1] - h / 2], [c[0] + w / 2, c[1] - h / 2], [c[0] + w / 2, c[1] + h / 2],
             [c[0] - w / 2, c[1] + h / 2]] for c, (w, h) in boxes]


def _free(point, polygons, margin):
    from shapely.geometry import Point, Polygon
    return all(Polygon(p).distance(Point(point)) > margin for p in polygons)


def make_setting(kind: str, agents: int, seconds: float, rng: np.random.Generator) -> Setting:
    half = {"terrain": 14.0, "obstacles": 14.0, "crowd": 6.0}[kind]
    polygons = _boxes(rng, 7, half) if kind == "obstacles" else []
    starts: list[np.ndarray] = []
    while len(starts) < agents:
        p = rng.uniform(-half, half, 2)
        if _free(p, polygons, 0.8) and all(np.linalg.norm(p - q) > 1.2 for q in starts):
            starts.append(p)
    spec = []
    for i, p in enumerate(starts):
        for _ in range(100):  # a goal across the area, off the obstacles
            goal = -p + rng.uniform(-3, 3, 2) if kind == "crowd" else rng.uniform(-half, half, 2)
            if _free(goal, polygons, 0.8) and np.linalg.norm(goal - p) > 4.0:
                break
        spec.append({"id": f"agent{i}", "position": p.tolist(), "heading": float(np.arctan2(*(goal - p)[::-1])),
                     "speed": float(rng.uniform(1.0, 1.5)), "waypoints": [{"position": goal.tolist()}]})
    scene = CrowdScene.from_dict({"version": 1, "duration": seconds, "fps": 30, "seed": int(rng.integers(1 << 30)),
                                  "agents": spec, "obstacles": [{"polygon": p, "height": 2.0} for p in polygons]})
    terrain = training_terrain(rng, tiles=5) if kind == "terrain" else None
    return Setting(scene, terrain, [Obstacle3D(p, 2.0) for p in polygons])


def plans_for(kind: str, setting: Setting, rng, options: PacerEvalOptions):
    scene = setting.scene
    if kind == "procedural":
        pos, head = zip(*(random_paths(rng, 1, scene.duration, max_speed=2.0, start=a.position) for a in scene.agents))
        return np.concatenate(pos), np.concatenate(head)
    from .. import pipeline
    result = pipeline.plan(scene, kind, planner_options=options.trace_options if kind == "trace" else None)
    return result.plan_positions, result.plan_headings


# ---------------------------------------------------------------- measures


def _angular_speeds(quats: np.ndarray, fps: float) -> np.ndarray:
    """(..., F, 24, 4) -> (..., F-1, 23) rad/s of every joint's local rotation (pelvis excluded)."""
    rel = quat_mul(quat_conj(quats[..., :-1, 1:, :]), quats[..., 1:, 1:, :])
    return np.linalg.norm(quat_to_axis_angle(rel), axis=-1) * fps


def mocap_joint_speeds() -> np.ndarray:
    db = load_database()
    same_clip = db.clip_index[1:] == db.clip_index[:-1]
    return _angular_speeds(db.quats, db.fps)[same_clip].mean(axis=0)


def style_measures(motion: dict, contacts: np.ndarray, mocap: np.ndarray) -> tuple[float, float]:
    fps = float(motion["fps"])
    feet = motion["joint_positions"][:, :, FOOT_JOINTS, :2]
    speed = np.linalg.norm(np.diff(feet, axis=1), axis=-1)  # m per frame
    planted = contacts[:, 1:] & contacts[:, :-1]
    skating = float(speed[planted].mean() * 100) if planted.any() else float("nan")
    joint = _angular_speeds(motion["joint_quaternions"].astype(np.float64), fps).mean(axis=(0, 1))
    return skating, float(np.abs(joint - mocap).mean())


def following_error(root: np.ndarray, fps: float, plan: np.ndarray, plan_dt: float = 0.1) -> float:
    idx = np.minimum(np.round(np.arange(plan.shape[1]) * plan_dt * fps).astype(int), root.shape[1] - 1)
    return float(np.linalg.norm(root[:, idx, :2] - plan, axis=-1).mean())


def physics_measures(extras: dict, motion: dict, mocap: np.ndarray) -> dict:
    """Fail rate and its parts, style measures and assist of one rollout, from its `physics_*` extras."""
    touched = np.zeros(len(extras["physics_fell"]), bool)
    contact = np.isin(extras["physics_event_kind"], [EVENT_KINDS.index("hit_obstacle"), EVENT_KINDS.index("hit_agent")])
    touched[extras["physics_event_agent"][contact]] = True
    fell, lost = extras["physics_fell"], extras["physics_lost"]
    skating, joint = style_measures(motion, motion["foot_contacts"], mocap)
    return {"fail": float(np.mean(fell | lost | touched)), "fell": float(np.mean(fell)), "lost": float(np.mean(lost)),
            "touched": float(np.mean(touched)), "skating": skating, "joint_speed": joint,
            "assist_mean": float(np.mean(extras["physics_assist_force_mean"])),
            "assist_max": float(np.max(extras["physics_assist_force_max"]))}


def run(options: PacerEvalOptions, progress=print) -> list[dict]:
    mocap = mocap_joint_speeds()
    rows: dict[tuple, list[dict]] = {}
    for kind in options.settings:
        for s in range(options.scenes):
            rng = np.random.default_rng((options.seed, SETTINGS.index(kind), s))
            setting = make_setting(kind, options.agents, options.seconds, rng)
            shapes = random_shapes(rng, options.agents)
            for plan_kind in options.plans:
                start = time.perf_counter()
                pos, head = plans_for(plan_kind, setting, rng, options)
                planned = time.perf_counter() - start
                out = follow_plans(pos, head, 0.1, shapes, setting.heightfield, setting.obstacles, fps=30,
                                   seed=s, policy_path=options.policy)
                rows.setdefault((kind, plan_kind, "physics"), []).append({
                    **physics_measures(out["extras"], out, mocap),
                    "follow": following_error(out["root_positions"], 30.0, pos), "plan_s": planned,
                    "physics_s": float(out["timings"]["physics"])})
                if plan_kind == "orca":
                    kin = animate(pos, head, 0.1, shapes, height_at=setting.heightfield.height_at
                                  if setting.heightfield else None, fps=30, seed=s)
                    skating_k, joint_k = style_measures(kin, kin["foot_contacts"][..., :4], mocap)
                    rows.setdefault((kind, "orca", "kinematic"), []).append({
                        "follow": following_error(kin["root_positions"], 30.0, pos), "skating": skating_k,
                        "joint_speed": joint_k})
                progress(f"{kind} scene {s + 1}/{options.scenes}, {plan_kind}: fail "
                         f"{rows[(kind, plan_kind, 'physics')][-1]['fail']:.2f}")
    return [{"setting": k[0], "plans": k[1], "motion": k[2],
             **{m: float(np.nanmean([r[m] for r in v])) for m in v[0]}} for k, v in rows.items()]


# ---------------------------------------------------------------- the full system (Tables 3 and 4)

SYSTEM_ROWS = ("procedural", "orca", "trace_none", "trace", "trace_value")
GUIDANCE = {"terrain": "waypoints", "obstacles": "obstacle_avoidance", "crowd": "agent_avoidance"}
PAPER_SYSTEM = {  # Table 3 (fail, follow err, discrim) and Table 4 (waypoint err with / without value guidance)
    ("terrain", "procedural"): (0.133, 0.680, None), ("terrain", "trace_none"): (0.093, 0.104, None),
    ("terrain", "trace"): (0.107, 0.111, 0.541), ("terrain", "trace_value"): (0.100, 0.112, 0.481),
    ("obstacles", "procedural"): (0.307, 0.948, None), ("obstacles", "trace_none"): (0.125, 0.093, None),
    ("obstacles", "trace"): (0.063, 0.089, 1.065), ("obstacles", "trace_value"): (0.178, 0.113, 0.929),
    ("crowd", "procedural"): (0.127, 0.371, None), ("crowd", "trace_none"): (0.087, 0.082, None),
    ("crowd", "trace"): (0.013, 0.071, 0.248), ("crowd", "trace_value"): (0.053, 0.084, 0.175),
}


def _system_scene(setting: Setting, kind: str, row: str, rng) -> CrowdScene:
    """The setting's scene with the row's guidance: none, or waypoints plus the setting's own guidance."""
    data = setting.scene.to_dict()
    for a in data["agents"]:
        a["body"] = {"height": float(rng.uniform(1.5, 1.95)), "gender": str(rng.choice(["female", "male"]))}
    flags = {"waypoints": row != "trace_none", "obstacle_avoidance": False, "agent_avoidance": False,
             "social_groups": False}
    if row != "trace_none":
        flags[GUIDANCE[kind]] = True
    data["guidance"] = {**data.get("guidance", {}), **flags}
    if setting.heightfield is not None:
        hf = setting.heightfield
        data["terrain"] = {"heights": hf.heights.tolist(), "origin": list(hf.origin), "cell": hf.cell}
    return CrowdScene.from_dict(data)


def run_system(options: PacerEvalOptions, value_path=None, progress=print) -> list[dict]:
    """Closed loop (plan 5.2 s, simulate 2 s, replan from the simulated bodies) for the planner rows; the
    procedural paths are followed open loop, as PACER was trained on them."""
    from .. import pipeline
    from .value import ValueGuidance

    mocap = mocap_joint_speeds()
    rows: dict[tuple, list[dict]] = {}
    for kind in options.settings:
        for s in range(options.scenes):
            rng = np.random.default_rng((options.seed, SETTINGS.index(kind), s))
            setting = make_setting(kind, options.agents, options.seconds, rng)
            goals = np.array([a.waypoints[-1].position for a in setting.scene.agents])
            for row in options.plans:
                scene = _system_scene(setting, kind, row, np.random.default_rng((options.seed, s)))
                start = time.perf_counter()
                if row == "procedural":
                    pos, head = plans_for("procedural", setting, np.random.default_rng((options.seed, s, 1)), options)
                    result = pipeline.animate(scene, CrowdResult(scene.agent_ids, 0.1, pos, head), "physics",
                                              policy=options.policy)
                else:
                    planner_options = {}
                    if row == "trace_none":
                        planner_options["guidance_mode"] = "none"
                    if row == "trace_value":
                        planner_options["value_fn"] = ValueGuidance(value_path, setting.heightfield)
                    result = pipeline.run_pipeline(scene, "orca" if row == "orca" else "trace", "physics",
                                                   planner_options=planner_options or None, policy=options.policy)
                rows.setdefault((kind, row, "physics"), []).append({
                    **physics_measures(result.extras, result.motion, mocap),
                    "follow": float(np.mean(result.extras["physics_reference_error"])),
                    "waypoint": float(np.linalg.norm(result.plan_positions[:, -1] - goals, axis=1).mean()),
                    "seconds": time.perf_counter() - start})
                progress(f"{kind} scene {s + 1}/{options.scenes}, {row}: fail {rows[(kind, row, 'physics')][-1]['fail']:.2f}")
    return [{"setting": k[0], "plans": k[1], "motion": k[2],
             **{m: float(np.nanmean([r[m] for r in v])) for m in v[0]}} for k, v in rows.items()]


def system_table(rows: list[dict], options: PacerEvalOptions, command: str) -> str:
    lines = [
        "# The full system: TRACE plans, PACER-style physics follows, TRACE replans (the paper's Tables 3 and 4)", "",
        f"Command: `{command}`", "",
        f"{options.scenes} scene(s) per setting x {options.agents} characters, {options.seconds:g} s, seed {options.seed}. "
        "Planner rows run the closed loop (plan 5.2 s, simulate 2 s, replan from the simulated bodies); "
        "procedural paths (PACER's training distribution, blind to obstacles and agents) are followed open loop. "
        "trace_none: unguided TRACE; trace: waypoint guidance plus the setting's guidance (terrain: waypoints only; "
        "obstacles: obstacle avoidance; crowd: agent avoidance); trace_value: the same plus the tracker's task "
        "value (pace/value.py). Fail = fell, or pelvis 0.5 m off its reference, or touched an obstacle or another "
        "agent. Following error: mean pelvis distance from the kinematic reference of the plan being followed (m). "
        "Waypoint error: final position to the last waypoint (m). Paper numbers in brackets; the paper's TRACE row "
        "of Table 3 and the 'no' row of Table 4 differ for obstacles and crowd (0.063 / 0.220, 0.013 / 0.063 fail); "
        "Table 3's is shown for trace, Table 4's 'yes' for trace_value.", "",
        "| setting | plans | fail (paper) | fell | lost | touched | follow err (paper) | waypoint err (paper) | "
        "skating | joint speed | assist mean / max N |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        paper = PAPER_SYSTEM.get((r["setting"], r["plans"]))
        pf = f" ({paper[0]:.3f})" if paper else ""
        pe = f" ({paper[1]:.3f})" if paper else ""
        pw = f" ({paper[2]:.3f})" if paper and paper[2] is not None else ""
        lines.append(f"| {r['setting']} | {r['plans']} | {r['fail']:.3f}{pf} | {r['fell']:.3f} | {r['lost']:.3f} | "
                     f"{r['touched']:.3f} | {r['follow']:.3f}{pe} | {r['waypoint']:.2f}{pw} | {r['skating']:.2f} | "
                     f"{r['joint_speed']:.2f} | {r['assist_mean']:.0f} / {r['assist_max']:.0f} |")
    return "\n".join(lines) + "\n"


def table(rows: list[dict], options: PacerEvalOptions, command: str) -> str:
    def f(r, key, digits=3):
        return f"{r[key]:.{digits}f}" if key in r else "-"

    lines = [
        "# PACER evaluation (the paper's Table 3 settings)", "",
        f"Command: `{command}`", "",
        f"{options.scenes} scene(s) per setting x {options.agents} characters with random bodies, "
        f"{options.seconds:g} s each, seed {options.seed}. Fail = fell, or pelvis 0.5 m off its reference, or touched "
        "an obstacle or another agent (the paper's definition); its parts are given. Following error: mean pelvis "
        "distance from the plan (m). Skating: horizontal speed of a planted foot (cm per 30 Hz frame). Joint speed: "
        "mean over joints of |mean angular speed - the mocap clips'| (rad/s). Assist: root-assist force (N); the "
        "target is zero. The discriminator reward needs the AMP stage, not trained yet.", "",
        "| setting | plans | motion | fail (paper) | fell | lost | touched | follow err (paper) | skating | "
        "joint speed | assist mean / max N | discrim (paper) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        paper = PAPER.get((r["setting"], r["plans"])) if r["motion"] == "physics" else None
        pf = f" ({paper[0]:.3f})" if paper else ""
        pe = f" ({paper[1]:.3f})" if paper else ""
        pd = f"- ({paper[2]:.3f})" if paper else "-"
        assist = f"{r['assist_mean']:.0f} / {r['assist_max']:.0f}" if "assist_mean" in r else "-"
        lines.append(f"| {r['setting']} | {r['plans']} | {r['motion']} | {f(r, 'fail')}{pf} | {f(r, 'fell')} | "
                     f"{f(r, 'lost')} | {f(r, 'touched')} | {f(r, 'follow')}{pe} | {f(r, 'skating', 2)} | "
                     f"{f(r, 'joint_speed', 2)} | {assist} | {pd} |")
    return "\n".join(lines) + "\n"


def main(argv=None, system: bool = False) -> int:
    """`eval pacer` (plans followed open loop) or, with `system`, `eval system` (the closed loop)."""
    name = "system" if system else "pacer"
    p = argparse.ArgumentParser(prog=f"python -m trace_pace_addon eval {name}", description=__doc__.split("\n\n")[0])
    p.add_argument("--agents", type=int, default=30)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--scenes", type=int, default=2, help="scenes per setting")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--settings", default=",".join(SETTINGS))
    p.add_argument("--plans", default=",".join(SYSTEM_ROWS if system else PLANS))
    p.add_argument("--policy", default=None, help="tracker weights (default assets/pace/tracker.pt)")
    p.add_argument("--out", default=None, help="write the table here (e.g. docs/results/pacer.md)")
    p.add_argument("--value", default=None, help="task value for the trace_value row (default assets/pace/value.pt)")
    args = p.parse_args(argv)
    options = PacerEvalOptions(agents=args.agents, seconds=args.seconds, scenes=args.scenes, seed=args.seed,
                               settings=tuple(s for s in args.settings.split(",") if s),
                               plans=tuple(s for s in args.plans.split(",") if s), policy=args.policy)
    for field_name, allowed in (("settings", SETTINGS), ("plans", SYSTEM_ROWS if system else PLANS)):
        bad = set(getattr(options, field_name)) - set(allowed)
        if bad:
            p.error(f"--{field_name}: unknown {', '.join(sorted(bad))} (choose from {', '.join(allowed)})")
    command = f"python -m trace_pace_addon eval {name} " + " ".join(argv if argv is not None else [])
    if system:
        value = Path(args.value) if args.value else Path(__file__).resolve().parents[2] / "assets" / "pace" / "value.pt"
        if "trace_value" in options.plans and not value.is_file():
            p.error(f"--value: {value} not found (make it with `python -m trace_pace_addon train pace-value`)")
        text = system_table(run_system(options, value), options, command.strip())
    else:
        text = table(run(options), options, command.strip())
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
        print(f"wrote {args.out}")
    return 0
