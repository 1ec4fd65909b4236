"""Reference motion for the physics tracker: PACER's random training paths, animated by motion matching.

PACER trains on random 10 s paths (speed U[0, 3] m/s, |acceleration| <= 2 m/s^2, turn rate <= 2 rad/s).
Our tracker learns to follow the kinematic motion (`motion.kinematic`) along such paths, which gives it
natural poses from the mocap clips from the first sample (the CPU route in reference/PACER.md).
`ReferenceBank` holds that motion in MuJoCo's coordinates, with velocities, for every clip.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import numpy as np

from ..motion.body import BodyShape
from ..motion.kinematic import animate
from ..motion.skeleton import quat_conj, quat_mul, quat_to_axis_angle
from .humanoid import CONTROL_HZ, hinge_angles, root_quaternion

PLAN_DT = 0.1
CROWD_SPACING = 30.0  # m between the centres of training crowds: far enough that crowds never meet


def random_paths(rng: np.random.Generator, count: int, seconds: float = 10.0, max_speed: float = 3.0,
                 max_accel: float = 2.0, max_turn: float = 2.0, start=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """(count, T, 2) positions and (count, T) headings at 10 Hz, PACER's path distribution.

    Speed and turn rate are held for 1-3 s stretches, then redrawn; speed moves towards its target within
    the acceleration limit. A quarter of the stretches stand still, as pedestrians do.
    """
    steps = int(round(seconds / PLAN_DT)) + 1
    pos = np.zeros((count, steps, 2))
    head = np.zeros((count, steps))
    pos[:, 0] = start
    head[:, 0] = rng.uniform(-np.pi, np.pi, count)
    speed = np.zeros(count)
    target = np.zeros(count)
    turn = np.zeros(count)
    change = np.zeros(count)
    for t in range(1, steps):
        redraw = change <= 0
        k = int(redraw.sum())
        if k:
            target[redraw] = np.where(rng.random(k) < 0.25, 0.0, rng.uniform(0.3, max_speed, k))
            turn[redraw] = np.where(rng.random(k) < 0.4, 0.0, rng.uniform(-max_turn, max_turn, k))
            change[redraw] = rng.uniform(1.0, 3.0, k)
        change -= PLAN_DT
        speed += np.clip(target - speed, -max_accel * PLAN_DT, max_accel * PLAN_DT)
        head[:, t] = head[:, t - 1] + turn * PLAN_DT * np.minimum(speed / 0.5, 1.0)
        pos[:, t] = pos[:, t - 1] + speed[:, None] * PLAN_DT * np.stack([np.cos(head[:, t]), np.sin(head[:, t])], -1)
    return pos, head


def crowd_obstacles(rng: np.random.Generator, count: int, centre=(0.0, 0.0), half: float = 3.5) -> list[list]:
    """`count` box footprints (sides 1-2.5 m) inside a crowd's square of side 2 `half` round `centre`, their
    centres at least 2.5 m apart, so that the crowd's ORCA plans pass between and round them."""
    boxes: list[np.ndarray] = []
    while len(boxes) < count:
        c = rng.uniform(-half + 1.0, half - 1.0, 2)
        if all(np.linalg.norm(c - b[:2]) > 2.5 for b in boxes):
            boxes.append(np.r_[c, rng.uniform(1.0, 2.5, 2)])
    x, y = centre
    return [[[x + cx - w / 2, y + cy - h / 2], [x + cx + w / 2, y + cy - h / 2], [x + cx + w / 2, y + cy + h / 2],
             [x + cx - w / 2, y + cy + h / 2]] for cx, cy, w, h in boxes]


def crowd_paths(rng: np.random.Generator, count: int, seconds: float = 10.0, centre=(0.0, 0.0),
                half: float = 3.5, clearance: float = 0.5, max_speed: float = 1.8,
                obstacles: Sequence = ()) -> tuple[np.ndarray, np.ndarray]:
    """(count, T, 2) positions and (count, T) headings at 10 Hz: ORCA plans of `count` agents that start
    1.2 m apart in a square of side 2 `half` round `centre` and cross it to the far side, discs of
    `clearance` (0.5 m: the physics planning clearance when the tracker run started on crowds, a little
    under today's, clearance.py), so that bodies pass one another at least as closely as the product's
    plans let them. `obstacles`: footprints (world coordinates) that the plans go round at the same
    clearance; starts and goals lie 0.8 m off them."""
    from shapely.geometry import Point, Polygon

    from ..orca import plan_orca
    from ..scene import CrowdScene

    c = np.asarray(centre, float)
    shapes = [Polygon(o) for o in obstacles]
    free = lambda p: all(s.distance(Point(c + p)) > 0.8 for s in shapes)  # noqa: E731
    starts: list[np.ndarray] = []
    while len(starts) < count:
        p = rng.uniform(-half, half, 2)
        if free(p) and all(np.linalg.norm(p - q) > 1.2 for q in starts):
            starts.append(p)
    agents = []
    for i, p in enumerate(starts):
        for _ in range(100):  # across the square, off the obstacles
            goal = -p * rng.uniform(1.0, 1.6) + rng.uniform(-1.5, 1.5, 2)
            if free(goal):
                break
        else:  # nothing free across it (a box there): any free spot of the square
            goal = rng.uniform(-half, half, 2)
            while not free(goal):
                goal = rng.uniform(-half, half, 2)
        agents.append({"id": f"a{i}", "position": (c + p).tolist(), "heading": float(rng.uniform(-np.pi, np.pi)),
                       "speed": float(rng.uniform(0.8, max_speed)), "waypoints": [{"position": (c + goal).tolist()}],
                       "body": {"radius": clearance}})
    scene = CrowdScene.from_dict({"version": 1, "duration": seconds, "fps": 30, "seed": int(rng.integers(1 << 30)),
                                  "agents": agents, "obstacles": [{"polygon": o, "height": 2.0} for o in obstacles]})
    return plan_orca(scene)


def random_shapes(rng: np.random.Generator, count: int) -> list[BodyShape]:
    """Adult bodies: height 1.5-1.95 m, any gender mix, mild proportion and girth variation."""
    shapes = []
    for _ in range(count):
        base = BodyShape.from_height_gender(rng.uniform(1.5, 1.95), rng.uniform(0.0, 1.0))
        shapes.append(BodyShape(height=base.height, gender=base.gender, leg_ratio=base.leg_ratio * rng.uniform(0.95, 1.05),
                                arm_ratio=rng.uniform(0.95, 1.05), shoulder_width=base.shoulder_width,
                                hip_width=base.hip_width, torso_ratio=rng.uniform(0.95, 1.05),
                                girth=base.girth * rng.uniform(0.9, 1.15), head_size=rng.uniform(0.95, 1.05),
                                foot_length=rng.uniform(0.95, 1.05)))
    return shapes


@dataclass
class ReferenceBank:
    """Reference motion for C clips of F frames at 30 Hz, in MuJoCo's coordinates."""

    owner: np.ndarray         # (C,) index of the body (humanoid) each clip was made for
    root_pos: np.ndarray      # (C, F, 3) pelvis position, world
    root_quat: np.ndarray     # (C, F, 4) MuJoCo free-joint quaternion
    hinges: np.ndarray        # (C, F, 69), unwrapped over time
    root_vel: np.ndarray      # (C, F, 3) world
    root_angvel: np.ndarray   # (C, F, 3) body frame (MuJoCo's free-joint convention)
    hinge_vel: np.ndarray     # (C, F, 69)
    bodies: np.ndarray        # (C, F, 24, 3) joint positions, world
    plan_positions: np.ndarray  # (C, T, 2) the 10 Hz path each clip follows

    @property
    def frames(self) -> int:
        return self.root_pos.shape[1]


def _derivative(x: np.ndarray, dt: float) -> np.ndarray:
    return np.gradient(x, dt, axis=1)


def _angular_velocity_body(q: np.ndarray, dt: float) -> np.ndarray:
    """Body-frame angular velocity from a quaternion track (C, F, 4), central differences."""
    nxt = np.concatenate([q[:, 1:], q[:, -1:]], axis=1)
    prv = np.concatenate([q[:, :1], q[:, :-1]], axis=1)
    span = np.full(q.shape[:2], 2.0 * dt)
    span[:, 0] = span[:, -1] = dt
    rel = quat_mul(quat_conj(prv), nxt)  # body-frame rotation from prev to next
    return quat_to_axis_angle(rel) / span[..., None]


def make_bank(shapes: Sequence[BodyShape], clips_per_body: int, rng: np.random.Generator, seconds: float = 10.0,
              max_speed: float = 3.0, height_at: Optional[Callable] = None,
              starts: Optional[np.ndarray] = None, crowd: int = 0, crowd_clearance: float = 0.5,
              crowd_obstacles: Sequence = ()) -> ReferenceBank:
    """Random paths for every body, animated with the body's own proportions (motion matching + foot IK).

    `crowd` > 0: the bodies in crowds of that many (bodies k * crowd ... (k + 1) * crowd - 1), each crowd's
    clip j being one `crowd_paths` scene walked together, round its own centre CROWD_SPACING apart; body
    b's clip j is then bank clip b * clips_per_body + j, as without crowds. `crowd_obstacles`: per crowd,
    the footprints its plans go round (none given: open squares)."""
    owner = np.repeat(np.arange(len(shapes)), clips_per_body)
    start = np.zeros((len(shapes), 2)) if starts is None else np.asarray(starts, float)
    if crowd:
        paths = np.zeros((len(shapes), clips_per_body, int(round(seconds / PLAN_DT)) + 1, 2))
        heads = np.zeros(paths.shape[:-1])
        for g in range(len(shapes) // crowd):
            members = slice(g * crowd, (g + 1) * crowd)
            for j in range(clips_per_body):
                paths[members, j], heads[members, j] = crowd_paths(
                    rng, crowd, seconds, centre=(g * CROWD_SPACING, 0.0), clearance=crowd_clearance,
                    obstacles=crowd_obstacles[g] if len(crowd_obstacles) else ())
        paths, heads = paths.reshape(-1, *paths.shape[2:]), heads.reshape(-1, heads.shape[-1])
    else:
        paths, heads = [], []
        for b in range(len(shapes)):
            p, h = random_paths(rng, clips_per_body, seconds, max_speed, start=start[b])
            paths.append(p)
            heads.append(h)
        paths, heads = np.concatenate(paths), np.concatenate(heads)
    motion = animate(paths, heads, PLAN_DT, [shapes[b] for b in owner], height_at=height_at, fps=CONTROL_HZ,
                     seed=int(rng.integers(1 << 31)))
    return bank_from_motion(motion, owner, paths)


def bank_from_motion(motion: dict, owner: np.ndarray, plan_positions: np.ndarray) -> ReferenceBank:
    """A bank from `motion.kinematic.animate` output at the control rate (30 Hz)."""
    jq = motion["joint_quaternions"].astype(np.float64)
    dt = 1.0 / CONTROL_HZ
    root_pos = motion["root_positions"].astype(np.float64)
    root_quat = root_quaternion(jq[:, :, 0])
    hinges = np.unwrap(hinge_angles(jq), axis=1)
    return ReferenceBank(owner=np.asarray(owner), root_pos=root_pos, root_quat=root_quat, hinges=hinges,
                         root_vel=_derivative(root_pos, dt), root_angvel=_angular_velocity_body(root_quat, dt),
                         hinge_vel=_derivative(hinges, dt), bodies=motion["joint_positions"].astype(np.float64),
                         plan_positions=np.asarray(plan_positions))
