"""Plans -> physics: every agent a simulated humanoid in one MuJoCo world, following its plan.

Each plan is first given kinematic motion (`motion.kinematic`: motion matching on the terrain); the
tracking policy then drives the humanoid's PD targets around that reference while MuJoCo resolves
contacts with the terrain, the obstacles and the other humanoids. The root assist is applied at the
policy file's `run_assist` level (calibrated when the policy was bundled: the lowest level at which it
does not fall; `train.calibrate_assist`) and reported in newtons; the goal of training is zero.

Two ways in, one simulation (`PhysicsSim`):
- `follow_plans`: whole plans at once (open loop: `animate --motion physics` after a plan, `eval pacer`);
- `PhysicsFollower`: the follower of the replanning loop (`loop.py`): it simulates `seconds` of each new
  plan from where the bodies are, and the planner replans from the simulated states (trace, pace, retrace).
  A new plan's reference starts where the bodies stand and is blended in from the previous reference over
  BLEND seconds, so the PD targets never jump at a replan.

Nothing is hidden: a humanoid that falls (a non-foot body on the ground, or its head 0.4 m below the
reference's, which catches a body the assist holds up by the pelvis) gets a `fell` event with time
and place and is simulated on as it lies; one whose pelvis is more than 0.5 m off its reference (blocked,
pushed, stumbling) gets a `lost` event (PACER counts both as failures); contacts with obstacles and other
humanoids are events too when they press harder than `world.HIT_FORCE` (50 N, PACER's threshold; the
largest force of any touch, grazes included, is kept per agent). Output has the kinematic stage's motion keys, so bake and USD work unchanged.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from ..crowd_state import AgentEvent, CrowdState, Plan, Segment
from ..motion.body import BodyShape, rest_offsets
from ..motion.kinematic import animate, resample_motion
from ..motion.skeleton import JOINT_NAMES, forward_kinematics, quat_nlerp
from ..progress import Progress, ensure
from ..terrain import Heightfield
from ..threads import one_thread
from .env import Tracker, heading_of_root
from .humanoid import CONTROL_HZ, hinge_quaternions, pelvis_quaternion
from .reference import PLAN_DT, bank_from_motion
from .train import assist_cap_scales, load_policy
from .world import Obstacle3D, build_world

ASSETS = Path(__file__).resolve().parents[2] / "assets" / "pace"
DEFAULT_POLICY = ASSETS / "tracker.pt"
EVENT_KINDS = ("fell", "lost", "hit_obstacle", "hit_agent")
BLEND = 0.3  # seconds over which a new plan's reference takes over from the previous one


def _checked(path: Optional[str | Path]) -> Path:
    path = Path(path) if path else DEFAULT_POLICY
    if not path.is_file():
        raise FileNotFoundError(f"physics policy not found: {path} (train one with `python -m trace_pace_addon "
                                f"train pace --config configs/pace_tracker.json --run runs/pace_tracker`)")
    from ..assets_check import verify_asset
    verify_asset(path)
    return path


def load_tracker(path: Optional[str | Path] = None):
    """The tracking policy (the bundled one by default) and its file's metadata."""
    return load_policy(_checked(path))


class TrackerControl:
    """The tracking policy as a controller: residual actions from the tracker's observation."""

    def __init__(self, policy):
        self.policy = policy

    def __call__(self, tracker: Tracker) -> np.ndarray:
        with torch.no_grad():
            return self.policy.act(torch.from_numpy(tracker.observe()), deterministic=True).numpy()


def load_controller(path: Optional[str | Path] = None):
    """The controller in a policy file, the tracker's or a PACER-observation student's (student.py), and
    the file's metadata. Either one drives the bodies through `Tracker.advance`."""
    from .student import StudentControl, is_student_file, load_student
    path = _checked(path)
    if is_student_file(path):
        student, meta = load_student(path)
        return StudentControl(student), meta
    policy, meta = load_policy(path)
    return TrackerControl(policy), meta


def _at_plan_rate(positions: np.ndarray, dt: float) -> np.ndarray:
    """(N, T, 2) plan positions every `dt` seconds -> every PLAN_DT seconds (the reference bank's rate)."""
    if abs(dt - PLAN_DT) < 1e-9:
        return positions
    t = np.arange(positions.shape[1]) * dt
    new_t = np.arange(0.0, t[-1] + 1e-9, PLAN_DT)
    return np.stack([np.stack([np.interp(new_t, t, p[:, k]) for k in range(2)], -1) for p in positions])


def _blend_motion(old: dict, new: dict, frames: int) -> dict:
    """`new` with its first `frames` frames eased in from `old` (both kinematic motion at the same rate)."""
    n = min(frames, old["root_positions"].shape[1], new["root_positions"].shape[1])
    if n == 0:
        return new
    s = np.clip(np.arange(n) / frames, 0.0, 1.0)
    w = (s * s * (3.0 - 2.0 * s))  # 0 -> 1, smooth
    out = {k: np.array(v, copy=True) if isinstance(v, np.ndarray) else v for k, v in new.items()}
    for key in ("root_positions", "joint_positions"):
        wk = w.reshape((1, n) + (1,) * (new[key].ndim - 2))
        out[key][:, :n] = old[key][:, :n] * (1 - wk) + new[key][:, :n] * wk
    q_old, q_new = old["joint_quaternions"][:, :n].astype(np.float64), new["joint_quaternions"][:, :n].astype(np.float64)
    out["joint_quaternions"][:, :n] = quat_nlerp(q_old, q_new, np.broadcast_to(w[None, :, None], q_old.shape[:-1]))
    return out


def _tail(motion: dict, start: int) -> dict:
    return {k: (v[:, start:] if isinstance(v, np.ndarray) and v.ndim >= 2 and k != "body_shapes" else v)
            for k, v in motion.items()}


class PhysicsSim:
    """The humanoids of one scene in one MuJoCo world, their tracking policy, and what happened so far."""

    def __init__(self, shapes: Sequence[BodyShape], heightfield: Optional[Heightfield] = None,
                 obstacles: Sequence[Obstacle3D] = (), policy_path=None, seed: int = 0):
        self.controller, meta = load_controller(policy_path)
        self.assist = float(meta.get("run_assist", meta.get("assist", 0.0)))
        self.cap_scales = assist_cap_scales(meta)
        self.shapes = list(shapes)
        self.heightfield = heightfield or Heightfield.flat()
        self.seed = seed
        n = len(self.shapes)
        self.world = build_world(self.shapes, heightfield=self.heightfield, obstacles=obstacles, collide_agents=True)
        self.tracker: Optional[Tracker] = None
        self.reference: dict = {}
        self.time = 0.0
        self.fell, self.lost = np.zeros(n, bool), np.zeros(n, bool)
        self._touching_obstacle, self._touching_agent = np.zeros(n, bool), np.zeros(n, bool)
        self.force_sum, self.force_max = np.zeros(n), np.zeros(n)
        self.contact_force_max = np.zeros(n)  # graze or hit, obstacle or agent, newtons
        self.error_sum, self.frames_run = np.zeros(n), 0
        self.events: list[dict] = []

    def reference_for(self, plan_positions: np.ndarray, plan_headings: np.ndarray, plan_dt: float,
                      progress: Optional[Progress] = None) -> dict:
        """Kinematic motion along plans that start where the agents are now."""
        return animate(plan_positions, plan_headings, plan_dt, self.shapes, height_at=self.heightfield.height_at,
                       fps=CONTROL_HZ, seed=self.seed + int(round(self.time * CONTROL_HZ)), progress=progress)

    def set_reference(self, motion: dict, plan_positions: np.ndarray, plan_dt: float) -> None:
        """Track `motion` from now on: the first call places the bodies on it, later calls blend it in.
        The plan it was made from (starting now) is what a student controller observes."""
        n = len(self.shapes)
        first = self.tracker is None
        if not first and self.reference:
            motion = _blend_motion(self.reference, motion, int(round(BLEND * CONTROL_HZ)))
        bank = bank_from_motion(motion, np.arange(n), _at_plan_rate(plan_positions, plan_dt))
        self.tracker = Tracker(self.world, bank, self.shapes, assist=self.assist, cap_scales=self.cap_scales)
        self.tracker.clip[:] = np.arange(n)
        self.reference = motion
        if first:
            self.tracker.place(np.arange(n), np.arange(n), np.zeros(n, int))

    def pose(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pelvis positions (N, 3), skeleton joint quaternions (N, 24, 4), MuJoCo root quaternions (N, 4)."""
        pos, root_q, hinges = self.tracker.state()[:3]
        quats = np.concatenate([pelvis_quaternion(root_q)[:, None], hinge_quaternions(hinges)], axis=1)
        return pos.copy(), quats, root_q.copy()

    def run(self, frames: int, progress: Optional[Progress] = None) -> dict:
        """Simulate `frames` control steps; returns per-frame pelvis (N, F + 1, 3), quaternions (N, F + 1, 24, 4),
        MuJoCo root quaternions and foot contacts (N, F + 1, 4) at now, now + 1/30 ... now + F/30 (the
        contacts of frame 0 are those of frame 1: none are measured before a step)."""
        progress = ensure(progress)
        tr, n = self.tracker, len(self.shapes)
        root, quats = np.zeros((n, frames + 1, 3)), np.zeros((n, frames + 1, 24, 4))
        root_q, feet = np.zeros((n, frames + 1, 4)), np.zeros((n, frames + 1, 4), bool)
        root[:, 0], quats[:, 0], root_q[:, 0] = self.pose()
        with one_thread():  # the controller's actions the same on any thread count (threads.py)
            for f in range(1, frames + 1):
                tr.advance(self.controller(tr))
                root[:, f], quats[:, f], root_q[:, f] = self.pose()
                self.time += 1.0 / CONTROL_HZ
                self._account(tr, root[:, f])
                feet[:, f] = self._last_contacts.feet
                if f % 15 == 1:
                    progress.report((f - 1) / frames, f"physics {self.time:.1f} s")
        feet[:, 0] = feet[:, min(1, frames)]
        progress.report(1.0, f"physics {self.time:.1f} s")
        return {"root": root, "quats": quats, "root_quat": root_q, "feet": feet}

    def _account(self, tr: Tracker, pelvis: np.ndarray) -> None:
        contacts = self.world.contacts()
        self._last_contacts = contacts
        off = tr.off_reference()
        down = contacts.fallen | tr.collapsed()
        t = round(self.time, 4)
        for flags, was, kind in ((down, self.fell, "fell"), (off, self.lost, "lost"),
                                 (contacts.obstacle, self._touching_obstacle, "hit_obstacle"),
                                 (contacts.agent, self._touching_agent, "hit_agent")):
            for k in np.flatnonzero(flags & ~was):
                self.events.append({"agent": int(k), "kind": kind, "time": t, "position": pelvis[k].round(3).tolist()})
        self.fell |= down
        self.lost |= off
        self._touching_obstacle, self._touching_agent = contacts.obstacle, contacts.agent
        self.force_sum += tr.last_assist_force
        self.force_max = np.maximum(self.force_max, tr.last_assist_force)
        self.contact_force_max = np.maximum.reduce([self.contact_force_max, contacts.obstacle_force,
                                                    contacts.agent_force])
        self.error_sum += np.linalg.norm(pelvis - tr.bank.root_pos[tr.clip, tr.frame], axis=1)
        self.frames_run += 1

    def extras(self) -> dict:
        """What happened, as plain arrays for the CrowdResult's extras (no pickled dicts)."""
        ev = self.events
        frames = max(self.frames_run, 1)
        return {
            "physics_fell": self.fell.copy(), "physics_lost": self.lost.copy(),
            "physics_assist_force_mean": (self.force_sum / frames).astype(np.float32),
            "physics_assist_force_max": self.force_max.astype(np.float32),
            "physics_reference_error": (self.error_sum / frames).astype(np.float32),
            "physics_contact_force_max": self.contact_force_max.astype(np.float32),
            "physics_event_agent": np.array([e["agent"] for e in ev], np.int32),
            "physics_event_kind": np.array([EVENT_KINDS.index(e["kind"]) for e in ev], np.int8),
            "physics_event_time": np.array([e["time"] for e in ev], np.float32),
            "physics_event_position": np.array([e["position"] for e in ev], np.float32).reshape(-1, 3),
        }


def _motion_keys(root: np.ndarray, quats: np.ndarray, feet: np.ndarray, shapes, fps: float) -> dict:
    offsets = np.stack([rest_offsets(s) for s in shapes])[:, None]
    return {"fps": np.float32(fps), "joint_names": np.array(JOINT_NAMES),
            "root_positions": root.astype(np.float32), "joint_quaternions": quats.astype(np.float32),
            "joint_positions": forward_kinematics(root, quats, offsets).astype(np.float32),
            "body_shapes": np.stack([s.to_array() for s in shapes]).astype(np.float32), "foot_contacts": feet}


def follow_plans(plan_positions: np.ndarray, plan_headings: np.ndarray, plan_dt: float, shapes: Sequence[BodyShape],
                 heightfield: Optional[Heightfield] = None, obstacles: Sequence[Obstacle3D] = (), fps: int = 30,
                 seed: int = 0, policy_path=None, progress: Optional[Progress] = None) -> dict:
    """Simulate every agent following its whole plan (open loop). Returns the motion dict of
    `motion.kinematic.animate` (at `fps`) plus `events` (list of dicts), `assist_force_mean` and
    `assist_force_max` (N,) newtons, `fell` and `lost` (N,) bool (ever fell / ever drifted 0.5 m off the
    reference), `reference_error` (N,) mean pelvis distance from the kinematic reference, `extras` (the
    same as CrowdResult arrays) and `timings` (seconds: kinematic reference, world build, simulation)."""
    progress = ensure(progress)
    clock = [time.perf_counter()]
    sim = PhysicsSim(shapes, heightfield, obstacles, policy_path, seed)
    clock.append(time.perf_counter())
    progress.report(0.0, "kinematic reference")
    reference = sim.reference_for(plan_positions, plan_headings, plan_dt, progress.sub(0.0, 0.15))
    sim.set_reference(reference, plan_positions, plan_dt)
    clock.append(time.perf_counter())
    out = sim.run(reference["root_positions"].shape[1] - 1, progress.sub(0.15, 0.95))
    clock.append(time.perf_counter())
    root, quats, feet = out["root"], out["quats"], out["feet"]
    if fps != CONTROL_HZ:
        root, quats, picked = resample_motion(root, quats, CONTROL_HZ, fps)
        feet = feet[:, picked]
    progress.report(1.0, "physics done")
    extras = sim.extras()
    build, ref = clock[1] - clock[0], clock[2] - clock[1]
    return {**_motion_keys(root, quats, feet, shapes, fps), "events": sim.events, "fell": sim.fell, "lost": sim.lost,
            "assist_force_mean": extras["physics_assist_force_mean"],
            "assist_force_max": extras["physics_assist_force_max"],
            "reference_error": extras["physics_reference_error"], "extras": extras,
            "timings": {"reference": ref, "build": build, "physics": clock[3] - clock[2]}}


class PhysicsFollower:
    """The replanning loop's physics follower (see loop.py for the contract).

    The simulation is carried in state.follower_state and advanced in place (the loop never goes back).
    Motion frames at the scene's fps are interpolated from the 30 Hz simulation.
    """

    progress_share = 0.6

    def __init__(self, scene, policy_path=None):
        self.scene = scene
        self.shapes = [BodyShape.from_height_gender(a.body.height, a.body.gender) for a in scene.agents]
        self.heightfield = Heightfield.from_terrain(scene.terrain) if scene.terrain is not None else None
        self.obstacles = obstacles_from_scene(scene)
        self.policy_path = policy_path
        self.sim: Optional[PhysicsSim] = None

    def follow(self, plan: Plan, state: CrowdState, seconds: float, progress: Optional[Progress] = None) -> Segment:
        progress = ensure(progress)
        sim = state.follower_state
        first = sim is None
        if first:
            sim = PhysicsSim(self.shapes, self.heightfield, self.obstacles, self.policy_path, self.scene.seed)
        self.sim = sim
        path = np.concatenate([state.positions[:, -1:], plan.positions], 1)
        heads = np.concatenate([state.headings[:, -1:], plan.headings], 1)
        sim.set_reference(sim.reference_for(path, heads, plan.dt, progress.sub(0.0, 0.1)), path, plan.dt)
        frames = int(round(seconds * CONTROL_HZ))
        out = sim.run(frames, progress.sub(0.1, 1.0))
        sim.reference = _tail(sim.reference, frames)  # what the next plan's reference blends from
        root, quats, root_q, feet = out["root"], out["quats"], out["root_quat"], out["feet"]

        step = int(round(plan.dt * CONTROL_HZ))
        idx = np.arange(step, frames + 1, step)
        positions = root[:, idx, :2]
        previous = np.concatenate([state.positions[:, -1:], positions], 1)
        speeds = np.linalg.norm(np.diff(previous, axis=1), axis=-1) / plan.dt
        motion = self._motion(root, quats, feet, seconds, first)
        events = [AgentEvent(agent=e["agent"], kind=e["kind"], time=e["time"], position=tuple(e["position"][:2]))
                  for e in sim.events if e["time"] > state.time + 1e-9]
        return Segment(positions=positions, headings=heading_of_root(root_q[:, idx]), speeds=speeds, motion=motion,
                       events=events, follower_state=sim)

    def _motion(self, root, quats, feet, seconds, first) -> dict:
        fps = float(self.scene.fps)
        j = np.arange(0 if first else 1, int(round(seconds * fps)) + 1)
        x = j * CONTROL_HZ / fps  # positions in the 30 Hz frames of this segment (0 = its start)
        i0 = np.minimum(np.floor(x).astype(int), root.shape[1] - 1)
        i1 = np.minimum(i0 + 1, root.shape[1] - 1)
        u = x - i0
        r = root[:, i0] * (1 - u)[None, :, None] + root[:, i1] * u[None, :, None]
        q = quat_nlerp(quats[:, i0], quats[:, i1], np.broadcast_to(u[None, :, None], quats[:, i0].shape[:-1]))
        return _motion_keys(r, q, feet[:, np.round(x).astype(int)], self.shapes, fps)

    def extras(self) -> dict:
        return self.sim.extras() if self.sim is not None else {}


def obstacles_from_scene(scene) -> list[Obstacle3D]:
    return [Obstacle3D(polygon=o.polygon, height=o.height) for o in scene.obstacles]


def physics_summary(extras: dict, agent_ids) -> list[str]:
    """Lines for the CLI: falls with time and place, contact counts, the assist used, the speed cap, value
    guidance."""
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
    from ..speed_cap import cap_summary
    capped = cap_summary(extras, agent_ids)
    if capped:  # right after the counts: the plans the bodies followed were slower than planned
        lines.insert(1, capped)
    if bool(extras.get("value_guidance", False)):
        lines.insert(1, "plans guided by the tracker's task value too (--no-value-guidance turns it off)")
    return lines
