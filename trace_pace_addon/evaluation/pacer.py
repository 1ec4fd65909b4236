"""The physics evaluation in the paper's Table 3 settings: `python -m trace_pace_addon eval pacer` (plans
followed open loop; the closed loop is `system.py`, which shares these settings and measures).

Settings (30 characters with random bodies, 10 s rollouts):
- terrain: procedural terrain (slopes, stairs, rough and uneven ground, blocks; pace/terrains.py), no obstacles;
- obstacles: flat ground with large box obstacles;
- crowd: flat ground, 30 agents crossing a 12 m square.
Rows: the plans followed: "procedural" (PACER's own random training paths, blind to obstacles and other
agents), "orca" (the ORCA baseline's plans), "trace" (TRACE with the scene's guidance: waypoints, obstacle
and agent avoidance), each by physics; and "orca, kinematic" (motion matching on the ORCA plans) as the
reference for the style measures.
Columns: fail rate (fell, or pelvis 0.5 m off its reference, or pressed an obstacle or another agent harder
than PACER's 50 N: the paper's definition, with its parts; "grazed" counts any touch), following error
(mean pelvis distance from the plan, m), foot skating (mean horizontal speed of a foot in contact, cm per
30 Hz frame), joint-speed distance to the mocap set (mean over joints of |mean angular speed - mocap's|,
rad/s), root assist (N), and the discriminator reward of the style judge (pace/style.py: PACER's reward
formula, our own frozen discriminator, so its scale is not the paper's).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import ClassVar, Optional

import numpy as np

from ..motion.database import load_database
from ..motion.kinematic import animate
from ..motion.skeleton import quat_conj, quat_mul, quat_to_axis_angle
from ..pace.follow import EVENT_KINDS, follow_plans
from ..pace.reference import random_paths, random_shapes
from ..pace.style import StyleScore
from ..pace.terrains import training_terrain
from ..pace.world import Obstacle3D
from ..clearance import PHYSICS_CLEARANCE, widened
from ..speed_cap import capped_paths, check_cap, tracker_speed_cap
from ..scene import CrowdScene
from ..terrain import Heightfield

SETTINGS = ("terrain", "obstacles", "crowd")
PLANS = ("procedural", "orca", "trace")
PAPER = {  # Table 3 (fail rate, following error, discriminator reward); TRACE rows are the guided ones
    ("terrain", "procedural"): (0.133, 0.680, 1.950), ("terrain", "trace"): (0.107, 0.111, 2.113),
    ("obstacles", "procedural"): (0.307, 0.948, 2.278), ("obstacles", "trace"): (0.063, 0.089, 2.521),
    ("crowd", "procedural"): (0.127, 0.371, 2.320), ("crowd", "trace"): (0.013, 0.071, 2.402),
}
FOOT_JOINTS = (7, 8, 10, 11)  # ankles, toes


@dataclass(frozen=True, kw_only=True)
class PacerEvalOptions:
    agents: int = 30  # characters per scene
    seconds: float = 10.0
    scenes: int = 2  # per setting
    seed: int = 0
    settings: tuple[str, ...] = SETTINGS
    plans: tuple[str, ...] = PLANS
    policy: Optional[str] = None  # tracker weights; None = the bundled assets/pace/tracker.pt
    style: Optional[str] = None  # style judge; None = the bundled assets/pace/style.pt
    radius: float = 0.3  # agents' disc radius in the settings' scenes (collisions are the bodies' own)
    clearance: float = PHYSICS_CLEARANCE  # the planners see discs at least this wide (clearance.py)
    speed_cap: Optional[float] = None  # m/s plans are retimed to (speed_cap.py); None = the tracker's, 0 = off
    trace_options: dict = field(default_factory=dict)  # the TRACE planner's options for the trace rows

    ALLOWED_PLANS: ClassVar[tuple[str, ...]] = PLANS

    def check(self) -> None:
        """ValueError naming an unknown setting or plan row."""
        for name, allowed in (("settings", SETTINGS), ("plans", self.ALLOWED_PLANS)):
            bad = set(getattr(self, name)) - set(allowed)
            if bad:
                raise ValueError(f"--{name}: unknown {', '.join(sorted(bad))} (choose from {', '.join(allowed)})")
        if not 0.05 <= self.radius <= 0.6:
            raise ValueError(f"--radius: {self.radius:g} m is outside 0.05-0.6 m (starts lie 1.2 m apart)")
        if not 0.0 <= self.clearance <= 0.6:
            raise ValueError(f"--clearance: {self.clearance:g} m is outside 0-0.6 m (starts lie 1.2 m apart)")
        if self.speed_cap is not None:
            check_cap(self.speed_cap)

    def cap(self) -> float:
        """The speed cap in m/s (the tracker's training speed unless given; 0 = none)."""
        return tracker_speed_cap(self.policy) if self.speed_cap is None else float(self.speed_cap)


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


def make_setting(kind: str, agents: int, seconds: float, rng: np.random.Generator, radius: float = 0.3) -> Setting:
    """The setting's scene; `radius` is every agent's disc, the clearance planners keep (starts lie 1.2 m
    apart and 0.8 m off the obstacles, so up to 0.6 m is valid)."""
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
                     "speed": float(rng.uniform(1.0, 1.5)), "waypoints": [{"position": goal.tolist()}],
                     "body": {"radius": radius}})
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
    result = pipeline.plan(widened(scene, options.clearance), kind,
                           planner_options=options.trace_options if kind == "trace" else None)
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


def upright_style(extras: dict, motion: dict, judge: StyleScore) -> dict:
    """The judge's reward over every agent's motion before its first fall (`discrim`), and the share of
    agent-frames that leaves (`upright`)."""
    frames = motion["joint_quaternions"].shape[1]
    until = np.full(len(extras["physics_fell"]), frames)
    falls = extras["physics_event_kind"] == EVENT_KINDS.index("fell")
    for agent, t in zip(extras["physics_event_agent"][falls], extras["physics_event_time"][falls]):
        until[agent] = min(until[agent], int(t * float(motion["fps"])))
    return {"discrim": judge.reward(motion, until), "upright": float(until.sum() / (frames * len(until)))}


def contacts_by_kind(extras: dict) -> dict[str, np.ndarray]:
    """(N,) per agent: has it an obstacle contact ("hit_obstacle") / an agent contact ("hit_agent") event."""
    hit = {kind: np.zeros(len(extras["physics_fell"]), bool) for kind in ("hit_obstacle", "hit_agent")}
    for kind, agents in hit.items():
        agents[extras["physics_event_agent"][extras["physics_event_kind"] == EVENT_KINDS.index(kind)]] = True
    return hit


def physics_measures(extras: dict, motion: dict, mocap: np.ndarray, judge: StyleScore) -> dict:
    """Fail rate and its parts, style measures and assist of one rollout, from its `physics_*` extras."""
    hit = contacts_by_kind(extras)
    touched = hit["hit_obstacle"] | hit["hit_agent"]
    fell, lost = extras["physics_fell"], extras["physics_lost"]
    skating, joint = style_measures(motion, motion["foot_contacts"], mocap)
    return {**upright_style(extras, motion, judge), "fail": float(np.mean(fell | lost | touched)),
            "fell": float(np.mean(fell)), "lost": float(np.mean(lost)), "touched": float(np.mean(touched)),
            "touched_obstacle": float(np.mean(hit["hit_obstacle"])), "touched_agent": float(np.mean(hit["hit_agent"])),
            "grazed": float(np.mean(extras["physics_contact_force_max"] > 0)),
            "skating": skating, "joint_speed": joint,
            "assist_mean": float(np.mean(extras["physics_assist_force_mean"])),
            "assist_max": float(np.max(extras["physics_assist_force_max"]))}


def scenes_of(options: PacerEvalOptions):
    """(setting, scene index, its generator, the Setting) for every scene of the evaluation, seeded per scene
    so that `eval pacer` and `eval system` see the same scenes."""
    for kind in options.settings:
        for s in range(options.scenes):
            rng = np.random.default_rng((options.seed, SETTINGS.index(kind), s))
            yield kind, s, rng, make_setting(kind, options.agents, options.seconds, rng, options.radius)


def averaged(rows: dict[tuple, list[dict]]) -> list[dict]:
    """One row per (setting, plans, motion): every measure's mean over the scenes."""
    return [{"setting": k[0], "plans": k[1], "motion": k[2],
             **{m: float(np.nanmean([r[m] for r in v])) for m in v[0]}} for k, v in rows.items()]


def run(options: PacerEvalOptions, progress=print) -> list[dict]:
    mocap = mocap_joint_speeds()
    judge = StyleScore(options.style)
    rows: dict[tuple, list[dict]] = {}
    cap = options.cap()
    for kind, s, rng, setting in scenes_of(options):
        shapes = random_shapes(rng, options.agents)
        for plan_kind in options.plans:
            start = time.perf_counter()
            pos, head = plans_for(plan_kind, setting, rng, options)
            planned = time.perf_counter() - start
            if cap:  # what physics follows (and is measured against): the plans retimed to the tracker's speed
                pos, head, _ = capped_paths(pos, head, 0.1, cap)
            out = follow_plans(pos, head, 0.1, shapes, setting.heightfield, setting.obstacles, fps=30,
                               seed=s, policy_path=options.policy)
            rows.setdefault((kind, plan_kind, "physics"), []).append({
                **physics_measures(out["extras"], out, mocap, judge),
                "follow": following_error(out["root_positions"], 30.0, pos), "plan_s": planned,
                "physics_s": float(out["timings"]["physics"])})
            if plan_kind == "orca":
                kin = animate(pos, head, 0.1, shapes, height_at=setting.heightfield.height_at
                              if setting.heightfield else None, fps=30, seed=s)
                skating_k, joint_k = style_measures(kin, kin["foot_contacts"][..., :4], mocap)
                rows.setdefault((kind, "orca", "kinematic"), []).append({
                    "follow": following_error(kin["root_positions"], 30.0, pos), "skating": skating_k,
                    "joint_speed": joint_k, "discrim": judge.reward(kin)})
            progress(f"{kind} scene {s + 1}/{options.scenes}, {plan_kind}: fail "
                     f"{rows[(kind, plan_kind, 'physics')][-1]['fail']:.2f}")
    return averaged(rows)


def cap_words(options: PacerEvalOptions) -> str:
    cap = options.cap()
    return f"plans retimed to at most {cap:g} m/s (speed_cap.py)" if cap else "plans not speed-capped"


def judge_line(options: PacerEvalOptions) -> str:
    info = StyleScore(options.style).info
    held = info.get("held_out_mocap", {}), info.get("held_out_rollouts", {})
    return (f"The judge scores held-out mocap {held[0].get('reward', float('nan')):.2f} and held-out tracker "
            f"rollouts {held[1].get('reward', float('nan')):.2f}.")


def table(rows: list[dict], options: PacerEvalOptions, command: str) -> str:
    def f(r, key, digits=3):
        return f"{r[key]:.{digits}f}" if key in r else "-"

    def touched(r):
        return f"{r['touched']:.3f} ({r['touched_obstacle']:.3f} / {r['touched_agent']:.3f})" if "touched" in r else "-"

    lines = [
        "# PACER evaluation (the paper's Table 3 settings)", "",
        f"Command: `{command}`", "",
        f"{options.scenes} scene(s) per setting x {options.agents} characters with random bodies, "
        f"{options.seconds:g} s each, seed {options.seed}, agent discs {options.radius:g} m, planned as "
        f"discs of {max(options.radius, options.clearance):g} m (clearance.py), {cap_words(options)}. Fail = fell, or pelvis 0.5 m off its reference, or touched "
        "an obstacle or another agent with more than 50 N (the paper's definition, PACER's contact threshold); its "
        "parts are given (an agent that touched both an obstacle and another agent counts once in 'touched' and in each of its "
        "parts), and 'grazed' counts agents that touched at all. Following error: mean pelvis "
        "distance from the plan (m). Skating: horizontal speed of a planted foot (cm per 30 Hz frame). Joint speed: "
        "mean over joints of |mean angular speed - the mocap clips'| (rad/s). Assist: root-assist force (N); the "
        "target is zero. Discrim: mean AMP reward -2 log(1 - D), over each body's motion before its first fall, of our style judge (pace/style.py), trained on "
        "mocap against the bundled tracker's walking: higher is more mocap-like; its scale is not the paper's "
        f"discriminator's. {judge_line(options)}", "",
        "| setting | plans | motion | fail (paper) | fell | lost | touched > 50 N (obstacle / agent) | grazed | follow err (paper) | "
        "skating | joint speed | assist mean / max N | discrim (paper) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        paper = PAPER.get((r["setting"], r["plans"])) if r["motion"] == "physics" else None
        pf = f" ({paper[0]:.3f})" if paper else ""
        pe = f" ({paper[1]:.3f})" if paper else ""
        pd = f"{f(r, 'discrim')}" + (f" ({paper[2]:.3f})" if paper else "")
        assist = f"{r['assist_mean']:.0f} / {r['assist_max']:.0f}" if "assist_mean" in r else "-"
        lines.append(f"| {r['setting']} | {r['plans']} | {r['motion']} | {f(r, 'fail')}{pf} | {f(r, 'fell')} | "
                     f"{f(r, 'lost')} | {touched(r)} | {f(r, 'grazed')} | {f(r, 'follow')}{pe} | {f(r, 'skating', 2)} | "
                     f"{f(r, 'joint_speed', 2)} | {assist} | {pd} |")
    return "\n".join(lines) + "\n"
