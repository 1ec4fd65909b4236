"""Plans -> physics: every agent a simulated humanoid in one MuJoCo world, following its plan.

Each plan is first given kinematic motion (`motion.kinematic`: motion matching on the terrain); the
tracking policy then drives the humanoid's PD targets around that reference while MuJoCo resolves
contacts with the terrain, the obstacles and the other humanoids. The root assist is applied at the
level the policy was trained down to (`assist` in the policy file) and reported in newtons; the goal
of training is zero.

Nothing is hidden: a humanoid that falls (a non-foot body on the ground) gets a `fell` event with time
and place and is simulated on as it lies; one whose pelvis is more than 0.5 m off its reference (blocked,
pushed, stumbling) gets a `lost` event (PACER counts both as failures); contacts with obstacles and other
humanoids are events too. Output has the kinematic stage's motion keys, so bake and
USD work unchanged.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from ..motion.body import BodyShape, rest_offsets
from ..motion.kinematic import animate, resample_motion
from ..motion.skeleton import JOINT_NAMES, forward_kinematics
from ..progress import Progress, ensure
from ..terrain import Heightfield
from .env import Tracker
from .humanoid import CONTROL_HZ, hinge_quaternions, pelvis_quaternion
from .reference import bank_from_motion
from .train import load_policy
from .world import Obstacle3D, build_world

ASSETS = Path(__file__).resolve().parents[2] / "assets" / "pace"
DEFAULT_POLICY = ASSETS / "tracker.pt"


def load_tracker(path: Optional[str | Path] = None):
    path = Path(path) if path else DEFAULT_POLICY
    if not path.is_file():
        raise FileNotFoundError(f"physics policy not found: {path} (train one with `python -m trace_pace_addon "
                                f"train pace --config configs/pace_tracker.json --run runs/pace_tracker`)")
    return load_policy(path)


def _events_from(flags: np.ndarray, was: np.ndarray, kind: str, t: float, pos: np.ndarray, events: list) -> None:
    for k in np.flatnonzero(flags & ~was):
        events.append({"agent": int(k), "kind": kind, "time": round(t, 4), "position": pos[k].round(3).tolist()})


def follow_plans(plan_positions: np.ndarray, plan_headings: np.ndarray, plan_dt: float, shapes: Sequence[BodyShape],
                 heightfield: Optional[Heightfield] = None, obstacles: Sequence[Obstacle3D] = (), fps: int = 30,
                 seed: int = 0, policy_path=None, progress: Optional[Progress] = None) -> dict:
    """Simulate every agent following its plan. Returns the motion dict of `motion.kinematic.animate`
    (at `fps`) plus `events` (list of dicts), `assist_force_mean` and `assist_force_max` (N,) newtons,
    `fell` and `lost` (N,) bool (ever fell / ever drifted 0.5 m off the reference), `reference_error` (N,) mean pelvis distance from the kinematic reference, and
    `timings` (seconds spent on the kinematic reference, building the world, simulating)."""
    progress = ensure(progress)
    clock = [time.perf_counter()]
    policy, meta = load_tracker(policy_path)
    heightfield = heightfield or Heightfield.flat()
    n = len(shapes)
    progress.report(0.0, "kinematic reference")
    motion = animate(plan_positions, plan_headings, plan_dt, list(shapes), height_at=heightfield.height_at,
                     fps=CONTROL_HZ, seed=seed, progress=progress.sub(0.0, 0.15))
    bank = bank_from_motion(motion, np.arange(n), plan_positions)
    clock.append(time.perf_counter())
    progress.report(0.15, "building the physics world")
    world = build_world(shapes, heightfield=heightfield, obstacles=obstacles, collide_agents=True)
    tracker = Tracker(world, bank, shapes, assist=float(meta.get("assist", 0.0)))
    tracker.place(np.arange(n), np.arange(n), np.zeros(n, int))
    clock.append(time.perf_counter())

    frames = bank.frames
    root = np.zeros((n, frames, 3))
    quats = np.zeros((n, frames, 24, 4))
    feet = np.zeros((n, frames, 4), bool)
    force_sum, force_max = np.zeros(n), np.zeros(n)
    events: list[dict] = []
    fallen = np.zeros(n, bool)
    lost = np.zeros(n, bool)
    touching_obstacle = np.zeros(n, bool)
    touching_agent = np.zeros(n, bool)
    error_sum = np.zeros(n)

    def record(f: int) -> None:
        pos, q, hinges = tracker._state()[:3]
        root[:, f] = pos
        quats[:, f, 0] = pelvis_quaternion(q)
        quats[:, f, 1:] = hinge_quaternions(hinges)
        error_sum[:] += np.linalg.norm(pos - bank.root_pos[:, f], axis=1)

    record(0)
    for f in range(1, frames):
        with torch.no_grad():
            action = policy.act(torch.from_numpy(tracker.observe()), deterministic=True).numpy()
        tracker.advance(action)
        record(f)
        force_sum += tracker.last_assist_force
        force_max = np.maximum(force_max, tracker.last_assist_force)
        contacts = world.contacts()
        feet[:, f] = contacts.feet
        t = f / CONTROL_HZ
        off = tracker.off_reference()
        _events_from(contacts.fallen, fallen, "fell", t, root[:, f], events)
        _events_from(off, lost, "lost", t, root[:, f], events)
        _events_from(contacts.obstacle, touching_obstacle, "hit_obstacle", t, root[:, f], events)
        _events_from(contacts.agent, touching_agent, "hit_agent", t, root[:, f], events)
        fallen |= contacts.fallen
        lost |= off
        touching_obstacle, touching_agent = contacts.obstacle, contacts.agent
        if f % 15 == 0:
            progress.report(0.15 + 0.8 * f / frames, f"physics {t:.1f}/{(frames - 1) / CONTROL_HZ:.1f} s")

    clock.append(time.perf_counter())
    if fps != CONTROL_HZ:
        root, quats, picked = resample_motion(root, quats, CONTROL_HZ, fps)
        feet = feet[:, picked]
    offsets = np.stack([rest_offsets(s) for s in shapes])[:, None]
    progress.report(1.0, "physics done")
    return {
        "fps": np.float32(fps),
        "joint_names": np.array(JOINT_NAMES),
        "root_positions": root.astype(np.float32),
        "joint_quaternions": quats.astype(np.float32),
        "joint_positions": forward_kinematics(root, quats, offsets).astype(np.float32),
        "body_shapes": np.stack([s.to_array() for s in shapes]).astype(np.float32),
        "foot_contacts": feet,
        "events": events,
        "fell": fallen,
        "lost": lost,
        "assist_force_mean": force_sum / max(frames - 1, 1),
        "assist_force_max": force_max,
        "reference_error": error_sum / frames,
        "timings": dict(zip(("reference", "build", "physics"), np.diff(clock))),
    }


def obstacles_from_scene(scene) -> list[Obstacle3D]:
    return [Obstacle3D(polygon=o.polygon, height=o.height) for o in scene.obstacles]



EVENT_KINDS = ("fell", "lost", "hit_obstacle", "hit_agent")


def physics_extras(out: dict) -> dict:
    """The rollout's events and assist as plain arrays for the CrowdResult's extras (no pickled dicts)."""
    events = out["events"]
    return {
        "physics_fell": np.asarray(out["fell"], bool),
        "physics_lost": np.asarray(out["lost"], bool),
        "physics_assist_force_mean": np.asarray(out["assist_force_mean"], np.float32),
        "physics_assist_force_max": np.asarray(out["assist_force_max"], np.float32),
        "physics_reference_error": np.asarray(out["reference_error"], np.float32),
        "physics_event_agent": np.array([e["agent"] for e in events], np.int32),
        "physics_event_kind": np.array([EVENT_KINDS.index(e["kind"]) for e in events], np.int8),
        "physics_event_time": np.array([e["time"] for e in events], np.float32),
        "physics_event_position": np.array([e["position"] for e in events], np.float32).reshape(-1, 3),
    }


def physics_summary(extras: dict, agent_ids) -> list[str]:
    """Lines for the CLI: falls with time and place, contact counts, the assist used."""
    lines = []
    kinds = extras["physics_event_kind"]
    for a, k, t, p in zip(extras["physics_event_agent"], kinds, extras["physics_event_time"],
                          extras["physics_event_position"]):
        if EVENT_KINDS[k] in ("fell", "lost"):
            what = "fell" if EVENT_KINDS[k] == "fell" else "lost its path (0.5 m off)"
            lines.append(f"  {agent_ids[a]} {what} at {t:.2f} s near ({p[0]:.1f}, {p[1]:.1f})")
    count = {kind: int(np.sum(kinds == i)) for i, kind in enumerate(EVENT_KINDS)}
    lines.insert(0, f"physics: {int(np.sum(extras['physics_fell']))} of {len(agent_ids)} fell, "
                    f"{int(np.sum(extras['physics_lost']))} lost their path; {count['hit_obstacle']} obstacle and "
                    f"{count['hit_agent']} agent contacts; root assist mean "
                    f"{float(np.mean(extras['physics_assist_force_mean'])):.0f} N, max "
                    f"{float(np.max(extras['physics_assist_force_max'], initial=0.0)):.0f} N")
    return lines
