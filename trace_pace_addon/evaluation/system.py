"""The full system in the paper's Tables 3 and 4 settings (`python -m trace_pace_addon eval system`): TRACE
plans 5.2 s, the physics tracker follows 2 s, TRACE replans from the simulated bodies, with and without the
setting's guidance and the tracker's task value as extra guidance. Settings and measures: `pacer.py`.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Optional

import numpy as np

from ..result import CrowdResult
from ..scene import CrowdScene
from ..pace.style import StyleScore
from .pacer import (PacerEvalOptions, Setting, averaged, cap_words, judge_line, mocap_joint_speeds, physics_measures,
                    plans_for, scenes_of)

SYSTEM_ROWS = ("procedural", "orca", "trace_none", "trace", "trace_value", "trace_all", "trace_all_value")
GUIDANCE = {"terrain": "waypoints", "obstacles": "obstacle_avoidance", "crowd": "agent_avoidance"}
PAPER_SYSTEM = {  # Tables 3 and 4: fail, follow err, waypoint err (Table 4), discrim reward
    ("terrain", "procedural"): (0.133, 0.680, None, 1.950), ("terrain", "trace_none"): (0.093, 0.104, None, 1.887),
    ("terrain", "trace"): (0.107, 0.111, 0.541, 2.113), ("terrain", "trace_value"): (0.100, 0.112, 0.481, 2.162),
    ("obstacles", "procedural"): (0.307, 0.948, None, 2.278), ("obstacles", "trace_none"): (0.125, 0.093, None, 2.512),
    ("obstacles", "trace"): (0.063, 0.089, 1.065, 2.521), ("obstacles", "trace_value"): (0.178, 0.113, 0.929, 2.609),
    ("crowd", "procedural"): (0.127, 0.371, None, 2.320), ("crowd", "trace_none"): (0.087, 0.082, None, 2.374),
    ("crowd", "trace"): (0.013, 0.071, 0.248, 2.402), ("crowd", "trace_value"): (0.053, 0.084, 0.175, 2.607),
}


def _system_scene(setting: Setting, kind: str, row: str, rng) -> CrowdScene:
    """The setting's scene with the row's guidance: none; waypoints plus the setting's own guidance (the
    paper's rows); or, for "trace_all" and "trace_all_value", waypoints, obstacle and agent avoidance together
    (the product's)."""
    data = setting.scene.to_dict()
    for a in data["agents"]:
        a["body"] = {**a.get("body", {}), "height": float(rng.uniform(1.5, 1.95)),
                     "gender": str(rng.choice(["female", "male"]))}
    flags = {"waypoints": row != "trace_none", "obstacle_avoidance": False, "agent_avoidance": False,
             "social_groups": False}
    if row != "trace_none":
        flags[GUIDANCE[kind]] = True
    if row in ("trace_all", "trace_all_value"):
        flags.update(obstacle_avoidance=True, agent_avoidance=True)
    data["guidance"] = {**data.get("guidance", {}), **flags}
    if setting.heightfield is not None:
        hf = setting.heightfield
        data["terrain"] = {"heights": hf.heights.tolist(), "origin": list(hf.origin), "cell": hf.cell}
    return CrowdScene.from_dict(data)


@dataclass(frozen=True, kw_only=True)
class SystemEvalOptions(PacerEvalOptions):
    ALLOWED_PLANS: ClassVar[tuple[str, ...]] = SYSTEM_ROWS
    plans: tuple[str, ...] = SYSTEM_ROWS
    value: Optional[Path] = None  # task value of the trace_value row; None = the bundled assets/pace/value.pt


def run_system(options: SystemEvalOptions, progress=print) -> list[dict]:
    """Closed loop (plan 5.2 s, simulate 2 s, replan from the simulated bodies) for the planner rows; the
    procedural paths are followed open loop, as PACER was trained on them."""
    from .. import pipeline
    from ..pace.value import DEFAULT_VALUE, ValueGuidance

    mocap = mocap_joint_speeds()
    judge = StyleScore(options.style)
    rows: dict[tuple, list[dict]] = {}
    for kind, s, _, setting in scenes_of(options):
        goals = np.array([a.waypoints[-1].position for a in setting.scene.agents])
        for row in options.plans:
            scene = _system_scene(setting, kind, row, np.random.default_rng((options.seed, s)))
            start = time.perf_counter()
            if row == "procedural":
                pos, head = plans_for("procedural", setting, np.random.default_rng((options.seed, s, 1)), options)
                result = pipeline.animate(scene, CrowdResult(scene.agent_ids, 0.1, pos, head), "physics",
                                          policy=options.policy, speed_cap=options.cap())
            else:
                planner_options = {"value_guidance": False} if row != "orca" else {}
                if row == "trace_none":
                    planner_options["guidance_mode"] = "none"
                if row in ("trace_value", "trace_all_value"):
                    planner_options["value_fn"] = ValueGuidance(options.value or DEFAULT_VALUE, setting.heightfield,
                                                                 [o.polygon for o in setting.obstacles])
                result = pipeline.run_pipeline(scene, "orca" if row == "orca" else "trace", "physics",
                                               planner_options=planner_options or None, policy=options.policy,
                                               clearance=options.clearance, speed_cap=options.cap())
            rows.setdefault((kind, row, "physics"), []).append({
                **physics_measures(result.extras, result.motion, mocap, judge),
                "follow": float(np.mean(result.extras["physics_reference_error"])),
                "waypoint": float(np.linalg.norm(result.plan_positions[:, -1] - goals, axis=1).mean()),
                "seconds": time.perf_counter() - start})
            progress(f"{kind} scene {s + 1}/{options.scenes}, {row}: fail {rows[(kind, row, 'physics')][-1]['fail']:.2f}")
    return averaged(rows)


def system_table(rows: list[dict], options: SystemEvalOptions, command: str) -> str:
    lines = [
        "# The full system: TRACE plans, PACER-style physics follows, TRACE replans (the paper's Tables 3 and 4)", "",
        f"Command: `{command}`", "",
        f"{options.scenes} scene(s) per setting x {options.agents} characters, {options.seconds:g} s, seed {options.seed}, "
        f"agent discs {options.radius:g} m, planned as discs of {max(options.radius, options.clearance):g} m (clearance.py), {cap_words(options)}. "
        "Planner rows run the closed loop (plan 5.2 s, simulate 2 s, replan from the simulated bodies); "
        "procedural paths (PACER's training distribution, blind to obstacles and agents) are followed open loop. "
        "trace_none: unguided TRACE; trace: waypoint guidance plus the setting's guidance (terrain: waypoints only; "
        "obstacles: obstacle avoidance; crowd: agent avoidance); trace_value: the same plus the tracker's task "
        "value (pace/value.py); trace_all: waypoints, obstacle and agent avoidance together, as the product plans (no "
        "row of the paper's); trace_all_value: the same plus the task value (the question whether value guidance should be on in the product). Fail = fell, or pelvis 0.5 m off its reference, or touched an obstacle or another "
        "agent with more than 50 N (PACER's contact threshold), split into obstacle and agent contacts (an agent may "
        "count in both); 'grazed' counts any touch. Following error: mean pelvis distance from the kinematic reference of the plan being followed (m). "
        "Waypoint error: final position to the last waypoint (m). Paper numbers in brackets; the paper's TRACE row "
        "of Table 3 and the 'no' row of Table 4 differ for obstacles and crowd (0.063 / 0.220, 0.013 / 0.063 fail); "
        "Table 3's is shown for trace, Table 4's 'yes' for trace_value. Discrim: mean AMP reward, over each body's motion before its first fall, of our style "
        f"judge (pace/style.py; its scale is not the paper's discriminator's). {judge_line(options)}", "",
        "| setting | plans | fail (paper) | fell | lost | touched > 50 N (obstacle / agent) | grazed | follow err (paper) | "
        "waypoint err (paper) | skating | joint speed | assist mean / max N | discrim (paper) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        paper = PAPER_SYSTEM.get((r["setting"], r["plans"]))
        pf = f" ({paper[0]:.3f})" if paper else ""
        pe = f" ({paper[1]:.3f})" if paper else ""
        pw = f" ({paper[2]:.3f})" if paper and paper[2] is not None else ""
        pd = f" ({paper[3]:.3f})" if paper else ""
        lines.append(f"| {r['setting']} | {r['plans']} | {r['fail']:.3f}{pf} | {r['fell']:.3f} | {r['lost']:.3f} | "
                     f"{r['touched']:.3f} ({r['touched_obstacle']:.3f} / {r['touched_agent']:.3f}) | {r['grazed']:.3f} | {r['follow']:.3f}{pe} | {r['waypoint']:.2f}{pw} | "
                     f"{r['skating']:.2f} | {r['joint_speed']:.2f} | {r['assist_mean']:.0f} / {r['assist_max']:.0f} | "
                     f"{r['discrim']:.3f}{pd} |")
    return "\n".join(lines) + "\n"
