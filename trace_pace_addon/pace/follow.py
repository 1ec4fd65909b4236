"""Plans -> physics: every agent a simulated humanoid in one MuJoCo world, following its plan.

Each plan is first given kinematic motion (`motion.kinematic`: motion matching on the terrain); the
tracking policy then drives the humanoid's PD targets around that reference while MuJoCo resolves
contacts with the terrain, the obstacles and the other humanoids. The root assist is applied at the
level the policy was trained down to (`assist` in the policy file) and reported in newtons; the goal
of training is zero.

Nothing is hidden: a humanoid that falls (a non-foot body on the ground, or its pelvis more than 0.5 m
off its reference) gets a `fell` event with time and place and is simulated on as it lies; contacts with
obstacles and other humanoids are events too. Output has the kinematic stage's motion keys, so bake and
USD work unchanged.
"""
from __future__ import annotations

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
    `fell` (N,) bool and `reference_error` (N,) mean pelvis distance from the kinematic reference."""
    progress = ensure(progress)
    policy, meta = load_tracker(policy_path)
    heightfield = heightfield or Heightfield.flat()
    n = len(shapes)
    progress.report(0.0, "kinematic reference")
    motion = animate(plan_positions, plan_headings, plan_dt, list(shapes), height_at=heightfield.height_at,
                     fps=CONTROL_HZ, seed=seed, progress=progress.sub(0.0, 0.15))
    bank = bank_from_motion(motion, np.arange(n), plan_positions)
    progress.report(0.15, "building the physics world")
    world = build_world(shapes, heightfield=heightfield, obstacles=obstacles, collide_agents=True)
    tracker = Tracker(world, bank, shapes, assist=float(meta.get("assist", 0.0)))
    tracker.place(np.arange(n), np.arange(n), np.zeros(n, int))

    frames = bank.frames
    root = np.zeros((n, frames, 3))
    quats = np.zeros((n, frames, 24, 4))
    feet = np.zeros((n, frames, 4), bool)
    force_sum, force_max = np.zeros(n), np.zeros(n)
    events: list[dict] = []
    fallen = np.zeros(n, bool)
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
        down = contacts.fallen | tracker.off_reference()
        _events_from(down, fallen, "fell", t, root[:, f], events)
        _events_from(contacts.obstacle, touching_obstacle, "hit_obstacle", t, root[:, f], events)
        _events_from(contacts.agent, touching_agent, "hit_agent", t, root[:, f], events)
        fallen |= down
        touching_obstacle, touching_agent = contacts.obstacle, contacts.agent
        if f % 15 == 0:
            progress.report(0.15 + 0.8 * f / frames, f"physics {t:.1f}/{(frames - 1) / CONTROL_HZ:.1f} s")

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
        "assist_force_mean": force_sum / max(frames - 1, 1),
        "assist_force_max": force_max,
        "reference_error": error_sum / frames,
    }


def obstacles_from_scene(scene) -> list[Obstacle3D]:
    return [Obstacle3D(polygon=o.polygon, height=o.height) for o in scene.obstacles]

