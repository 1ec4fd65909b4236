"""Batched reference-tracking environment: N humanoids in one MuJoCo world, each tracking its own clips.

The CPU route of reference/PACER.md, step 2:
- residual PD targets: the action is an offset (ACTION_SCALE rad per unit) added to the reference pose of
  the next frame, so a zero action already plays the reference;
- reference-state initialisation (episodes start at a random frame with the reference's velocities) and
  early termination (pelvis more than TERMINATE_DISTANCE from the reference, a non-foot body touching
  the ground, or the head COLLAPSE_DROP below the reference's);
- a root assist: a PD wrench on the pelvis towards the reference root, scaled by `assist` in [0, 1],
  which the training curriculum lowers to zero; its size is penalised in the reward and reported.
Observation (all in the heading frame of the humanoid's pelvis) and reward are documented at
`observe` and `_reward`.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from ..motion.body import BodyShape
from ..motion.skeleton import JOINT_NAMES, quat_conj, quat_mul, quat_rotate, quat_to_axis_angle, quat_to_matrix
from ..motion.database import heading_of
from .amp import pose_features
from .humanoid import NUM_HINGES, SUBSTEPS, pelvis_quaternion
from .reference import CROWD_SPACING, ReferenceBank, crowd_obstacles, make_bank, random_shapes
from .terrains import TILE, training_terrain
from .world import Obstacle3D, World, build_world

ACTION_SCALE = 0.3
TERMINATE_DISTANCE = 0.5  # m, pelvis from the reference pelvis
COLLAPSE_DROP = 0.4  # m: a head this far below the reference head has collapsed (the assist can hold a
#                      folded body up by the pelvis, with no non-foot body on the ground)
HEAD = JOINT_NAMES.index("head")
MAX_EPISODE = 300  # control steps (10 s)
KEY_BODIES = tuple(JOINT_NAMES.index(n) for n in ("head", "left_wrist", "right_wrist", "left_ankle", "right_ankle"))
ASSIST_KP, ASSIST_KD = 400.0, 40.0  # per kg: m/s^2 per metre, per m/s
ASSIST_ROT_KP, ASSIST_ROT_KD = 300.0, 30.0  # N m per rad, per rad/s, for a 77 kg body
GRAVITY = 9.81
ASSIST_MAX_WEIGHTS = 2.0  # the assist force is capped at this many body weights (times the level, see Tracker)
_DEFAULT_SHAPE = BodyShape().to_array()
_SHAPE_SCALE = np.array([0.15, 0.5, 0.05, 0.05, 0.05, 0.05, 0.05, 0.1, 0.05, 0.05], np.float32)


def heading_of_root(root_quat: np.ndarray) -> np.ndarray:
    """Heading (radians from +X) of MuJoCo root quaternions."""
    return heading_of(pelvis_quaternion(root_quat))


def _heading_inverse(heading: np.ndarray) -> np.ndarray:
    half = -0.5 * heading
    z = np.zeros_like(half)
    return np.stack([np.cos(half), z, z, np.sin(half)], -1)


def _six_d(q: np.ndarray) -> np.ndarray:
    m = quat_to_matrix(q)
    return m[..., :, :2].reshape(q.shape[:-1] + (6,))


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


@dataclass
class EnvConfig:
    num_envs: int = 32
    clips_per_body: int = 8
    clip_seconds: float = 10.0
    max_speed: float = 2.0
    terrain_tiles: int = 0  # 0: flat ground; else a terrains.training_terrain of this many tiles a side
    assist_cap_scales: bool = False  # the assist's force cap shrinks with its level (Tracker)
    style_features: bool = False  # step() reports each body's AMP frame features (amp.py)
    # 0: every body alone, blind to the others; k > 0: crowds of k bodies on flat ground, walking ORCA plans
    # across one another (reference.crowd_paths) with their bodies colliding; a contact above 50 N with
    # another body ends the episode, as PACER's termination does
    crowd: int = 0
    crowd_clearance: float = 0.5  # the crowds' ORCA disc radius (reference.crowd_paths); smaller: closer passes
    # crowd worlds only: this many box obstacles in each crowd's square (reference.crowd_obstacles, fixed for
    # the world), which its plans go round at crowd_clearance; a contact above 50 N with one ends the episode
    obstacles: int = 0
    seed: int = 0

    def check(self) -> None:
        if self.crowd and (self.num_envs % self.crowd or self.terrain_tiles):
            raise ValueError(f"crowd: {self.crowd} must divide num_envs ({self.num_envs}), on flat ground "
                             f"(terrain_tiles 0, not {self.terrain_tiles})")
        if self.obstacles and not self.crowd:
            raise ValueError(f"obstacles: {self.obstacles} needs crowd worlds (crowd > 0)")


class Tracker:
    """Humanoids of one world, each tracking a clip of a reference bank: observation, controls, state.

    Shared by training (`TrackingEnv`) and the rollout that turns plans into motion (`follow.py`).

    `cap_scales`: the assist force is capped at `assist` x ASSIST_MAX_WEIGHTS body weights instead of a
    fixed ASSIST_MAX_WEIGHTS. With a fixed cap, lowering the level only lowers the PD gains: a body that
    sags further gets the same support back from the larger error (the first runs kept ~550 N, 0.7 body
    weights, from level 0.5 down to 0.16), so the curriculum never took the support away.
    """

    OBS_SIZE = 1 + 6 + 6 + NUM_HINGES * 2 + 15 + NUM_HINGES + 3 + 1 + 6 + 3 + 15 + 10 + 1
    ACT_SIZE = NUM_HINGES

    def __init__(self, world: World, bank: ReferenceBank, shapes, assist: float = 0.0, cap_scales: bool = False):
        self.world, self.bank, self.shapes = world, bank, list(shapes)
        self.cap_scales = cap_scales
        n = world.size
        self.shape_obs = np.stack([(s.to_array() - _DEFAULT_SHAPE) / _SHAPE_SCALE for s in self.shapes])
        self.clip = np.zeros(n, int)
        self.frame = np.zeros(n, int)
        self.assist = assist
        self.last_assist_force = np.zeros(n)

    def place(self, envs: np.ndarray, clips: np.ndarray, frames: np.ndarray) -> None:
        """Put humanoids `envs` in their clip's reference state at `frames` (position and velocities)."""
        w, b = self.world, self.bank
        for k, c, f in zip(envs, clips, frames):
            self.clip[k], self.frame[k] = c, f
            w.set_state(k, b.root_pos[c, f], b.root_quat[c, f], b.hinges[c, f], b.root_vel[c, f],
                        b.root_angvel[c, f], b.hinge_vel[c, f])
        w.data.xfrc_applied[:] = 0.0
        mujoco.mj_forward(w.model, w.data)

    def state(self):
        w, d = self.world, self.world.data
        root = d.qpos[w.root_qpos[:, None] + np.arange(7)]
        vel = d.qvel[w.root_qvel[:, None] + np.arange(6)]
        return (root[:, :3], root[:, 3:], d.qpos[w.hinge_qpos], vel[:, :3], vel[:, 3:], d.qvel[w.hinge_qvel],
                d.xpos[w.bodies])

    def observe(self) -> np.ndarray:
        """Self state, the reference's next frame relative to it, body shape and assist level.

        Self: pelvis height above ground, pelvis rotation (6-D) in the heading frame, pelvis linear velocity
        (heading frame) and angular velocity (body frame), hinge angles and velocities (x0.1), key bodies
        (head, wrists, ankles) relative to the pelvis. Reference at the next frame: hinge offsets from now,
        pelvis offset, its height, rotation and velocity, key bodies; then 10 shape values and the assist.
        """
        b = self.bank
        pos, quat, hinges, vel, angvel, hinge_vel, bodies = self.state()
        c, f = self.clip, np.minimum(self.frame + 1, b.frames - 1)
        inv = _heading_inverse(heading_of_root(quat))
        ground = self.world.heightfield.height_at(pos[:, :2])
        ref_pos = b.root_pos[c, f]
        key = bodies[:, KEY_BODIES] - pos[:, None]
        ref_key = b.bodies[c, f][:, KEY_BODIES] - ref_pos[:, None]
        inv_k = inv[:, None]
        parts = [
            (pos[:, 2] - ground)[:, None], _six_d(quat_mul(inv, quat)), quat_rotate(inv, vel), angvel,
            hinges, 0.1 * hinge_vel, quat_rotate(inv_k, key).reshape(len(c), -1),
            _wrap(b.hinges[c, f] - hinges), quat_rotate(inv, ref_pos - pos),
            (ref_pos[:, 2] - self.world.heightfield.height_at(ref_pos[:, :2]))[:, None],
            _six_d(quat_mul(inv, b.root_quat[c, f])), quat_rotate(inv, b.root_vel[c, f]),
            quat_rotate(inv_k, ref_key).reshape(len(c), -1), self.shape_obs,
            np.full((len(c), 1), self.assist),
        ]
        return np.concatenate(parts, axis=1).astype(np.float32)

    # ------------------------------------------------------------ stepping

    def _apply_assist(self, c, f, pos, quat, vel, angvel) -> np.ndarray:
        w, b = self.world, self.bank
        m = w.masses[:, None]
        force = self.assist * m * (ASSIST_KP * (b.root_pos[c, f] - pos) + ASSIST_KD * (b.root_vel[c, f] - vel))
        err = quat_to_axis_angle(quat_mul(b.root_quat[c, f], quat_conj(quat)))  # world frame
        ang_world = quat_rotate(quat, angvel)
        ref_ang_world = quat_rotate(b.root_quat[c, f], b.root_angvel[c, f])
        torque = self.assist * (m / 77.0) * (ASSIST_ROT_KP * err + ASSIST_ROT_KD * (ref_ang_world - ang_world))
        # Never more than twice the body's weight (and the matching torque): a body blocked by a wall while its
        # reference walks on would otherwise be dragged through it by a force growing with the distance.
        cap = ASSIST_MAX_WEIGHTS * m[:, 0] * GRAVITY * (self.assist if self.cap_scales else 1.0)
        norm = np.linalg.norm(force, axis=1)
        force *= np.minimum(1.0, cap / np.maximum(norm, 1e-9))[:, None]
        torque_norm = np.linalg.norm(torque, axis=1)
        torque *= np.minimum(1.0, cap * 0.3 / np.maximum(torque_norm, 1e-9))[:, None]
        w.data.xfrc_applied[w.bodies[:, 0], :3] = force
        w.data.xfrc_applied[w.bodies[:, 0], 3:] = torque
        return np.linalg.norm(force, axis=1)

    def reference_targets(self) -> np.ndarray:
        """(N, 69) the reference's hinge angles at the next frame: the PD targets of a zero action."""
        return self.bank.hinges[self.clip, np.minimum(self.frame + 1, self.bank.frames - 1)]

    def advance(self, actions: np.ndarray) -> None:
        """One control step: PD targets = next reference pose + residual actions, assist, physics."""
        w, b, d = self.world, self.bank, self.world.data
        c, f = self.clip, np.minimum(self.frame + 1, b.frames - 1)
        d.ctrl[w.actuators] = self.reference_targets() + ACTION_SCALE * np.clip(actions, -4.0, 4.0)
        force_sum = np.zeros(w.size)
        for _ in range(SUBSTEPS):
            pos, quat, _, vel, angvel, _, _ = self.state()
            if self.assist > 0:
                force_sum += self._apply_assist(c, f, pos, quat, vel, angvel)
            mujoco.mj_step(w.model, d)
        self.last_assist_force = force_sum / SUBSTEPS
        self.frame = f

    def collapsed(self) -> np.ndarray:
        """(N,) the head is more than COLLAPSE_DROP below the reference head."""
        head = self.world.data.xpos[self.world.bodies[:, HEAD], 2]
        return self.bank.bodies[self.clip, self.frame, HEAD, 2] - head > COLLAPSE_DROP

    def off_reference(self) -> np.ndarray:
        """(N,) pelvis further than TERMINATE_DISTANCE from the reference pelvis."""
        pos = self.state()[0]
        return np.linalg.norm(pos - self.bank.root_pos[self.clip, self.frame], axis=1) > TERMINATE_DISTANCE


class TrackingEnv(Tracker):
    """Training: random bodies, random clips; `reset()` -> obs, `step(actions)` -> (obs, reward,
    terminated, truncated, info), with automatic resets at a random frame of a random clip of the body."""

    def __init__(self, config: EnvConfig):
        config.check()
        self.config = config
        self.rng = np.random.default_rng(config.seed)
        shapes = random_shapes(self.rng, config.num_envs)
        terrain = training_terrain(self.rng, config.terrain_tiles) if config.terrain_tiles else None
        self.shapes = shapes
        groups = config.num_envs // max(config.crowd, 1)
        self.crowd_obstacles = [crowd_obstacles(self.rng, config.obstacles, (g * CROWD_SPACING, 0.0))
                                for g in range(groups)] if config.obstacles else []
        spread = np.c_[np.arange(config.num_envs) * 2.0, np.zeros((config.num_envs, 2))]  # apart until placed
        world = build_world(shapes, spread, heightfield=terrain, collide_agents=config.crowd > 0,
                            obstacles=[Obstacle3D(o, 2.0) for group in self.crowd_obstacles for o in group])
        self.world = world
        super().__init__(world, self._make_bank(), shapes, assist=1.0, cap_scales=config.assist_cap_scales)
        self.clips_of = [np.flatnonzero(self.bank.owner == k) for k in range(config.num_envs)]
        self.age = np.zeros(config.num_envs, int)
        self.crowd_clip = np.zeros(config.num_envs // max(config.crowd, 1), int)  # each crowd's scene

    def _make_bank(self) -> ReferenceBank:
        c = self.config
        hf = self.world.heightfield
        starts = None
        if c.terrain_tiles:  # anywhere but the outer tiles, so that paths rarely leave the terrain
            half = c.terrain_tiles * TILE / 2 - TILE
            starts = self.rng.uniform(-half, half, (len(self.shapes), 2))
        return make_bank(self.shapes, c.clips_per_body, self.rng, c.clip_seconds, c.max_speed,
                         height_at=hf.height_at if c.terrain_tiles else None, starts=starts, crowd=c.crowd,
                         crowd_clearance=c.crowd_clearance, crowd_obstacles=self.crowd_obstacles)

    def refresh_clips(self) -> None:
        """New random paths for the same bodies."""
        self.bank = self._make_bank()

    def _reset_envs(self, envs: np.ndarray) -> None:
        if self.config.crowd:
            return self._reset_crowds(envs)
        clips = [self.rng.choice(self.clips_of[k]) for k in envs]
        frames = [int(self.rng.integers(0, self.bank.frames - 30)) for _ in envs]
        self.age[envs] = 0
        self.place(envs, clips, frames)

    def _reset_crowds(self, envs: np.ndarray) -> None:
        """Crowds whose clip ended start a new scene at a random frame together; a body that failed while
        its crowd walks on goes back into its reference at the crowd's frame, so a crowd stays in step."""
        k = self.config.crowd
        ended = np.unique(envs[self.frame[envs] >= self.bank.frames - 1] // k)
        self.crowd_clip[ended] = self.rng.integers(0, self.config.clips_per_body, len(ended))
        start = {int(g): int(self.rng.integers(0, self.bank.frames - 30)) for g in ended}
        members = np.unique(np.concatenate([envs, (ended[:, None] * k + np.arange(k)).ravel()])).astype(int)
        groups = members // k
        frames = [start.get(int(g), int(self.frame[m])) for m, g in zip(members, groups)]
        clips = [self.clips_of[m][self.crowd_clip[g]] for m, g in zip(members, groups)]
        self.age[members] = 0
        self.place(members, clips, frames)

    def reset(self) -> np.ndarray:
        self.frame[:] = self.bank.frames - 1  # every crowd starts a new scene
        self._reset_envs(np.arange(self.config.num_envs))
        return self.observe()

    def step(self, actions: np.ndarray):
        self.advance(actions)
        self.age += 1
        contacts = self.world.contacts()
        fell = contacts.fallen | self.collapsed()
        reward, far = self._reward(fell)
        hit = contacts.agent  # never where bodies are alone: their worlds do not collide them
        terminated = fell | far | hit | contacts.obstacle
        ended = self.frame >= self.bank.frames - 1
        # a crowd's clip ends for all its bodies at once; a body alone also ends at the episode limit
        truncated = ~terminated & (ended if self.config.crowd else ended | (self.age >= MAX_EPISODE))
        info = {"assist_force": self.last_assist_force.copy(), "fell": fell, "far": far, "hit_agent": hit,
                "hit_obstacle": contacts.obstacle}
        if self.config.style_features:  # the frame this step ended in, before any reset replaces it
            info["style_frame"] = self.pose_features()
        done = terminated | truncated
        if done.any():
            info["final_obs"] = self.observe()[done]
            self._reset_envs(np.flatnonzero(done))
            if self.config.style_features:
                info["style_restart"] = self.pose_features()[done]
        return self.observe(), reward.astype(np.float32), terminated, truncated, info

    def pose_features(self) -> np.ndarray:
        _, quat, hinges = self.state()[:3]
        return pose_features(quat, hinges)

    def _reward(self, fell):
        """DeepMimic-style tracking terms, minus the assist used (as a fraction of body weight).

        0.5 pose + 0.05 joint velocity + 0.15 key bodies (relative to the pelvis) + 0.2 pelvis position
        + 0.1 pelvis rotation; each term is exp(-k * squared error).
        """
        b = self.bank
        pos, quat, hinges, _, _, hinge_vel, bodies = self.state()
        c, f = self.clip, self.frame
        pose = np.sum(_wrap(hinges - b.hinges[c, f]) ** 2, axis=1)
        speed = np.sum((hinge_vel - b.hinge_vel[c, f]) ** 2, axis=1)
        key = (bodies[:, KEY_BODIES] - pos[:, None]) - (b.bodies[c, f][:, KEY_BODIES] - b.root_pos[c, f][:, None])
        root_err = np.linalg.norm(pos - b.root_pos[c, f], axis=1)
        rot_err = np.linalg.norm(quat_to_axis_angle(quat_mul(b.root_quat[c, f], quat_conj(quat))), axis=1)
        r = (0.5 * np.exp(-2.0 * pose) + 0.05 * np.exp(-0.1 * speed) + 0.15 * np.exp(-40.0 * np.sum(key ** 2, (1, 2)))
             + 0.2 * np.exp(-10.0 * root_err ** 2) + 0.1 * np.exp(-2.0 * rot_err ** 2))
        r -= 0.1 * self.last_assist_force / (self.world.masses * GRAVITY)
        return r, root_err > TERMINATE_DISTANCE
