"""Kinematic locomotion that follows a plan: motion matching + root correction + foot locking IK.

1. Motion matching (all agents at once): every ``QUERY_EVERY`` frames each agent searches the database
   for the frame whose future root path best matches its plan and whose feet match its current pose;
   switches are hidden by inertialization (the pose offset at the switch decays over ``BLEND_TIME``).
2. The character's root integrates the clip's root velocity and is pulled toward the plan (time
   constant ``ROOT_PULL``), so it stays within centimetres of the plan.
3. Feet in contact are locked where they landed (ankle, then toe as the heel lifts), the remaining
   correction fades out during swing; two-bone IK puts the ankles there, on the terrain.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d

from .body import BodyShape, leg_length, rest_offsets
from .database import FEET, FUTURE_FRAMES, POSE, STANDING, TOES, TRAJECTORY, MotionDatabase, load_database, rotate_2d
from .skeleton import (JOINT_NAMES, PARENTS, forward_kinematics, quat_about_z, quat_between, quat_conj,
                       quat_from_axis_angle, quat_identity, quat_mul, quat_nlerp, quat_rotate)

QUERY_EVERY = 4            # frames between searches (0.13 s)
BLEND_TIME = 0.3           # s, inertialization decay
SWITCH_MARGIN = 0.05       # a new match must beat the current continuation by this much
ROOT_PULL = 0.15           # s, time constant pulling the root to the plan
HEADING_PULL = 0.2         # s
IDLE_DISTANCE = 0.1        # m over the next second: below this the agent stands
SWING_RELEASE = 0.75       # per-frame decay of the foot-lock correction during swing
MAX_LOCK_OFFSET = 0.3      # m (for a database-sized body): beyond this a locked foot lets go
STEP_DISTANCE = 0.3        # a planted foot this far (x MAX_LOCK_OFFSET) from its clip place steps there
STEP_FRAMES = 10           # duration of that corrective step
STEP_HEIGHT = 0.25         # its foot lift (x MAX_LOCK_OFFSET)
AGENTS_PER_CHUNK = 64      # agents animated together (memory grows with agents x frames)
HIPS = (JOINT_NAMES.index("left_hip"), JOINT_NAMES.index("right_hip"))
KNEES = (JOINT_NAMES.index("left_knee"), JOINT_NAMES.index("right_knee"))


def _resample_plan(plan_positions, plan_headings, plan_dt, fps, extra):
    """Plan at the motion rate, extended ``extra`` frames by extrapolating its last velocity."""
    n, t = plan_headings.shape
    frames = int(round((t - 1) * plan_dt * fps)) + 1
    times = np.arange(frames + extra) / fps
    plan_t = np.arange(t) * plan_dt
    headings = np.unwrap(plan_headings, axis=1)
    if t > 1:
        last_v = (plan_positions[:, -1] - plan_positions[:, -2]) / plan_dt
    else:
        last_v = np.zeros((n, 2))
    beyond = np.clip(times - plan_t[-1], 0.0, None)
    pos = np.stack([np.stack([np.interp(times, plan_t, plan_positions[i, :, d]) for d in range(2)], -1)
                    for i in range(n)]) + beyond[None, :, None] * last_v[:, None]
    head = np.stack([np.interp(times, plan_t, headings[i]) for i in range(n)])
    return pos, head, frames


class _Matcher:
    """Nearest-neighbour search over the database's valid frames (squared distance via a matmul)."""

    def __init__(self, db: MotionDatabase):
        self.db = db
        self.rows = np.flatnonzero(db.valid)
        feats = db.features[self.rows].astype(np.float32)
        self.feats_t = np.ascontiguousarray(feats.T)
        self.sq_norms = np.sum(feats.astype(np.float64) ** 2, axis=1).astype(np.float32)
        no_pose = feats.copy()
        no_pose[:, POSE] = 0.0
        self.no_pose_t = np.ascontiguousarray(no_pose.T)
        self.no_pose_sq = np.sum(no_pose ** 2, axis=1)

    def _query_vector(self, traj_raw, current, standing):
        db = self.db
        q = db.features[current].astype(np.float32)
        q[:, TRAJECTORY] = (traj_raw - db.feature_mean[TRAJECTORY]) * db.feature_scale[TRAJECTORY]
        q[:, STANDING] = standing * db.feature_scale[STANDING]
        return q

    def best(self, traj_raw, current, standing):
        """Best valid frame (N,), its cost (N,), and the cost of continuing the current frame (N,)."""
        q = self._query_vector(traj_raw, current, standing)
        cost = self.sq_norms - 2.0 * (q @ self.feats_t)  # + |q|^2, the same for every frame
        col = np.argmin(cost, axis=1)
        q_sq = np.sum(q.astype(np.float64) ** 2, axis=1)
        best_cost = cost[np.arange(len(q)), col] + q_sq
        current_cost = np.sum((self.db.features[current] - q) ** 2, axis=1)
        current_cost[~self.db.valid[current]] = np.inf
        return self.rows[col], best_cost, current_cost

    def start(self, traj_raw, standing, rng, choices=5):
        """Starting frames matching the path only; each agent takes one of its best few at random."""
        q = self._query_vector(traj_raw, np.zeros(len(traj_raw), dtype=int), standing)
        q[:, POSE] = 0.0
        cost = self.no_pose_sq - 2.0 * (q @ self.no_pose_t)
        top = np.argsort(cost, axis=1)[:, :choices]
        return self.rows[top[np.arange(len(q)), rng.integers(0, choices, len(q))]]


def _trajectory_query(pos, head, f, root, heading, scale):
    future = f + np.array(FUTURE_FRAMES)
    rel = rotate_2d(pos[:, future] - root[:, None], -heading[:, None]) / scale[:, None, None]
    dh = head[:, future] - heading[:, None]
    raw = np.concatenate([rel.reshape(len(root), -1),
                          np.stack([np.cos(dh), np.sin(dh)], -1).reshape(len(root), -1)], axis=1)
    standing = np.linalg.norm(pos[:, future[-1]] - pos[:, f], axis=-1) < IDLE_DISTANCE
    return raw, standing.astype(float)


def _blend_weight(t):
    s = np.clip(t / BLEND_TIME, 0.0, 1.0)
    return 1.0 - s * s * (3.0 - 2.0 * s)


def _match_and_play(db, pos, head, frames, scale, rng, progress):
    """Motion matching for every agent: database pose per frame and the character's root path."""
    n = len(pos)
    dt = 1.0 / db.fps
    matcher = _Matcher(db)
    idx_out = np.empty((n, frames), dtype=int)
    since_out = np.empty((n, frames))
    offset_out = np.empty((n, frames), dtype=int)  # row of the offset table each frame uses
    # Inertialization offsets: each agent's current one, and a table of all of them (row 0: none).
    cur_q, cur_p = quat_identity((n, 24)), np.zeros((n, 3))
    table_q, table_p, table_rows = [quat_identity((1, 24))], [np.zeros((1, 3))], 1
    root_out = np.empty((n, frames, 2))
    heading_out = np.empty((n, frames))
    root, heading = pos[:, 0].copy(), head[:, 0].copy()
    raw, standing = _trajectory_query(pos, head, 0, root, heading, scale)
    # Start each agent at one of its five best matches, so a crowd does not walk in step.
    idx = matcher.start(raw, standing, rng)
    current_offset = np.zeros(n, dtype=int)
    since = np.full(n, BLEND_TIME)
    pull_p = 1.0 - np.exp(-dt / ROOT_PULL)
    pull_h = 1.0 - np.exp(-dt / HEADING_PULL)
    for f in range(frames):
        if f > 0:
            heading = heading + db.yaw_rate[idx] * dt
            root = root + rotate_2d(db.root_velocity[idx] * scale[:, None], heading) * dt
            root += pull_p * (pos[:, f] - root)
            heading += pull_h * np.angle(np.exp(1j * (head[:, f] - heading)))
            idx = idx + 1
            since += dt
            if f % QUERY_EVERY == 0:
                raw, standing = _trajectory_query(pos, head, f, root, heading, scale)
                best, best_cost, current_cost = matcher.best(raw, idx, standing)
                near = (db.clip_index[best] == db.clip_index[idx]) & (np.abs(best - idx) <= 3)
                switch = (best_cost < current_cost - SWITCH_MARGIN) & ~near | ~db.valid[idx]
                if np.any(switch):
                    # The new offset takes the new frame to the pose shown now; it then decays to zero.
                    w = _blend_weight(since[switch])
                    shown_q = quat_mul(quat_nlerp(quat_identity(), cur_q[switch], w[:, None]), db.quats[idx[switch]])
                    shown_p = db.pelvis_offset[idx[switch]] + w[:, None] * cur_p[switch]
                    cur_q[switch] = quat_mul(shown_q, quat_conj(db.quats[best[switch]]))
                    cur_p[switch] = shown_p - db.pelvis_offset[best[switch]]
                    table_q.append(cur_q[switch])
                    table_p.append(cur_p[switch])
                    current_offset[switch] = table_rows + np.arange(np.count_nonzero(switch))
                    table_rows += np.count_nonzero(switch)
                    since[switch] = 0.0
                    idx = np.where(switch, best, idx)
        idx_out[:, f] = idx
        since_out[:, f] = since
        offset_out[:, f] = current_offset
        root_out[:, f] = root
        heading_out[:, f] = heading
        if progress is not None and f % 30 == 0:
            progress.report(0.6 * f / frames, "motion matching")
    # Apply the decaying offsets to every frame at once.
    off_q = np.concatenate(table_q)[offset_out]
    off_p = np.concatenate(table_p)[offset_out]
    w = _blend_weight(since_out)
    quats = quat_mul(quat_nlerp(quat_identity(), off_q, w[..., None]), db.quats[idx_out])
    pelvis = db.pelvis_offset[idx_out] + w[..., None] * off_p
    return quats, pelvis, db.contacts[idx_out], db.standing[idx_out], root_out, heading_out


def _foot_offsets(ankle_xy, toe_xy, ankle_contact, toe_contact, idle, max_offset):
    """Foot corrections that keep planted feet still: horizontal (N, F, 2, 2), lift and stepping (N, F, 2).

    The correction fades out while a foot swings. When standing (idle (N, F)), a foot planted far from
    where the clip wants it (after a sudden stop, say) takes a short corrective step.
    """
    n, frames = ankle_xy.shape[:2]
    out = np.zeros((n, frames, 2, 2))
    lift = np.zeros((n, frames, 2))
    stepping_out = np.zeros((n, frames, 2), dtype=bool)
    offset = np.zeros((n, 2, 2))
    lock = np.zeros((n, 2, 2))
    kind = np.zeros((n, 2), dtype=int)  # 0 free, 1 ankle planted, 2 toe planted
    step_left = np.zeros((n, 2), dtype=int)  # frames left in a corrective step
    for f in range(frames):
        new_kind = np.where(ankle_contact[:, f], 1, np.where(toe_contact[:, f], 2, 0))
        size = np.linalg.norm(offset, axis=-1)
        other_holds = (new_kind[:, ::-1] > 0) & (step_left[:, ::-1] == 0)
        start_step = ((new_kind > 0) & other_holds & (step_left == 0) & idle[:, f, None]
                      & (size > STEP_DISTANCE * max_offset[:, None]))
        start_step[:, 1] &= ~start_step[:, 0]  # one foot at a time
        step_left[start_step] = STEP_FRAMES
        stepping = step_left > 0
        stepping_out[:, f] = stepping
        new_kind[stepping] = 0
        lift[:, f] = STEP_HEIGHT * max_offset[:, None] * np.sin(np.pi * step_left / STEP_FRAMES)
        step_left[stepping] -= 1
        pivot = np.where((new_kind == 2)[..., None], toe_xy[:, f], ankle_xy[:, f])
        start = (new_kind != kind) & (new_kind > 0)
        lock[start] = (pivot + offset)[start]
        planted = new_kind > 0
        offset = np.where(planted[..., None], lock - pivot, offset * SWING_RELEASE)
        too_far = np.linalg.norm(offset, axis=-1) > max_offset[:, None]
        offset[too_far] *= SWING_RELEASE
        new_kind[too_far] = 0
        kind = new_kind
        out[:, f] = offset
    return out, lift, stepping_out


def two_bone_ik(local_q, glob_q, pos, hip, knee, ankle, target):
    """Rotate hip and knee (local quaternions, modified in place) so the ankle reaches target.

    The ankle keeps its world orientation. Arrays are (..., 24, ...) and target (..., 3).
    After D. Holden, "Simple two joint IK".
    """
    a, b, c = pos[..., hip, :], pos[..., knee, :], pos[..., ankle, :]
    a_gr, b_gr = glob_q[..., hip, :], glob_q[..., knee, :]

    def unit(v):
        return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)

    def angle_between(u, v):
        return np.arccos(np.clip(np.sum(unit(u) * unit(v), axis=-1), -1.0, 1.0))

    lab = np.linalg.norm(b - a, axis=-1)
    lcb = np.linalg.norm(b - c, axis=-1)
    lat = np.clip(np.linalg.norm(target - a, axis=-1), 1e-3, 0.999 * (lab + lcb))
    ac_ab_0 = angle_between(c - a, b - a)
    ba_bc_0 = angle_between(a - b, c - b)
    ac_at_0 = angle_between(c - a, target - a)
    ac_ab_1 = np.arccos(np.clip((lcb ** 2 - lab ** 2 - lat ** 2) / (-2 * lab * lat), -1, 1))
    ba_bc_1 = np.arccos(np.clip((lat ** 2 - lab ** 2 - lcb ** 2) / (-2 * lab * lcb), -1, 1))
    # Bend plane normal; the knee's lateral axis keeps it defined when the leg is straight.
    lateral = quat_rotate(b_gr, np.array([1.0, 0.0, 0.0]))
    axis0 = unit(np.cross(c - a, b - a) - 1e-3 * lateral)
    axis1 = unit(np.cross(c - a, target - a) + 1e-9 * axis0)
    r0 = quat_from_axis_angle(quat_rotate(quat_conj(a_gr), axis0), ac_ab_1 - ac_ab_0)
    r1 = quat_from_axis_angle(quat_rotate(quat_conj(b_gr), axis0), ba_bc_1 - ba_bc_0)
    r2 = quat_from_axis_angle(quat_rotate(quat_conj(a_gr), axis1), ac_at_0)
    ankle_global = glob_q[..., ankle, :]
    local_q[..., hip, :] = quat_mul(local_q[..., hip, :], quat_mul(r0, r2))
    local_q[..., knee, :] = quat_mul(local_q[..., knee, :], r1)
    knee_global = quat_mul(quat_mul(glob_q[..., PARENTS[hip], :], local_q[..., hip, :]), local_q[..., knee, :])
    local_q[..., ankle, :] = quat_mul(quat_conj(knee_global), ankle_global)


def pitch_feet_to_terrain(joint_q, root_pos, offsets, toe_clearance, planted, height_at):
    """Turn each planted foot about its ankle so the toe keeps its clip height above the terrain under it.

    toe_clearance (N, F, 2): toe height above the ground in the clip; planted (N, F, 2) in [0, 1] blends it in.
    """
    pos, glob = forward_kinematics(root_pos, joint_q, offsets, return_rotations=True)
    for side in range(2):
        ankle, toe, knee = FEET[side], TOES[side], KNEES[side]
        foot = pos[..., toe, :] - pos[..., ankle, :]
        length = np.linalg.norm(foot, axis=-1)
        want = toe_clearance[..., side] + _terrain(height_at, pos[..., toe, :2]) - pos[..., ankle, 2]
        dz = np.clip(want, -0.9 * length, 0.9 * length)
        flat = np.linalg.norm(foot[..., :2], axis=-1)
        horizontal = foot[..., :2] * (np.sqrt(length ** 2 - dz ** 2) / np.maximum(flat, 1e-9))[..., None]
        turn = quat_between(foot, np.concatenate([horizontal, dz[..., None]], -1))
        turn = quat_nlerp(quat_identity(turn.shape[:-1]), turn, planted[..., side])
        joint_q[..., ankle, :] = quat_mul(quat_conj(glob[..., knee, :]), quat_mul(turn, glob[..., ankle, :]))


def _terrain(height_at, xy):
    if height_at is None:
        return np.zeros(xy.shape[:-1])
    return np.asarray(height_at(xy.reshape(-1, 2)), dtype=float).reshape(xy.shape[:-1])


def resample_motion(root, quats, src_fps, fps):
    frames = root.shape[1]
    duration = (frames - 1) / src_fps
    count = int(round(duration * fps)) + 1
    x = np.arange(count) * (src_fps / fps)
    i0 = np.minimum(np.floor(x).astype(int), frames - 1)
    i1 = np.minimum(i0 + 1, frames - 1)
    u = (x - i0)
    root_r = root[:, i0] * (1 - u)[None, :, None] + root[:, i1] * u[None, :, None]
    quats_r = quat_nlerp(quats[:, i0], quats[:, i1], np.broadcast_to(u[None, :, None], quats[:, i0].shape[:-1]))
    return root_r, quats_r, i0


def _body_in_world(quats, pelvis, root, heading, scale, offsets, height_at):
    """Clip poses placed on the character's root: pelvis above the ground under the body, facing its heading."""
    pelvis_xy = root + rotate_2d(pelvis[..., :2] * scale[:, None, None], heading)
    joint_q = quats.copy()
    joint_q[:, :, 0] = quat_mul(quat_about_z(heading), quats[:, :, 0])
    flat = np.concatenate([pelvis_xy, pelvis[..., 2:] * scale[:, None, None]], -1)
    fk, glob = forward_kinematics(flat, joint_q, offsets, return_rotations=True)
    # The lowest ground under the feet and root (smoothed), so that both legs can reach it.
    ground_probe = np.concatenate([fk[:, :, FEET, :2], root[:, :, None]], axis=2)
    ground = gaussian_filter1d(_terrain(height_at, ground_probe).min(axis=2), 2.0, axis=1, mode="nearest")
    fk[..., 2] += ground[..., None]
    root_pos = flat + ground[..., None] * [0.0, 0.0, 1.0]
    return joint_q, root_pos, fk, glob, ground


def _place_feet(joint_q, root_pos, fk, glob, ground, contacts, idle, offsets, scale, height_at):
    """Lock planted feet, put ankles at their clip height above the terrain (leg IK), pitch feet to it.

    Updates joint_q, and contacts (a foot taking a corrective step is in the air), in place.
    """
    ankle_xy, toe_xy = fk[:, :, FEET, :2], fk[:, :, TOES, :2]
    correction, lift, stepping = _foot_offsets(ankle_xy, toe_xy, contacts[..., :2], contacts[..., 2:], idle,
                                               MAX_LOCK_OFFSET * scale)
    contacts &= ~np.concatenate([stepping, stepping], axis=-1)  # a stepping foot is in the air
    target_xy = ankle_xy + correction
    target_z = fk[:, :, FEET, 2] - ground[..., None] + _terrain(height_at, target_xy) + lift
    target = np.concatenate([target_xy, target_z[..., None]], -1)
    for side in range(2):
        two_bone_ik(joint_q, glob, fk, HIPS[side], KNEES[side], FEET[side], target[:, :, side])
    if height_at is not None:
        planted = gaussian_filter1d((contacts[..., :2] | contacts[..., 2:]).astype(float), 2.0, axis=1)
        toe_clearance = fk[:, :, TOES, 2] - ground[..., None]
        pitch_feet_to_terrain(joint_q, root_pos, offsets, toe_clearance, planted, height_at)


def animate(plan_positions, plan_headings, plan_dt, shapes, height_at=None, fps=30, seed=0, progress=None,
            database: MotionDatabase | None = None) -> dict:
    """Full-body motion following 2-D plans.

    plan_positions (N, T, 2) and plan_headings (N, T) radians from +X, every plan_dt seconds; shapes: one
    BodyShape (or smpl_model.SmplBody) per agent; height_at: terrain height callable (M, 2) -> (M,), or
    None for flat z = 0. Returns float32 arrays: fps, joint_names, root_positions (N, F, 3),
    joint_quaternions (N, F, 24, 4), joint_positions (N, F, 24, 3), body_shapes (N, 10), and
    foot_contacts (N, F, 4) bool [left ankle, right ankle, left toe, right toe].
    Agents are processed AGENTS_PER_CHUNK at a time, which bounds memory for large crowds.
    """
    db = database or load_database()
    plan_positions = np.asarray(plan_positions, dtype=float)
    plan_headings = np.asarray(plan_headings, dtype=float)
    n = plan_positions.shape[0]
    if len(shapes) != n:
        raise ValueError(f"got {len(shapes)} body shapes for {n} agents")
    starts = range(0, n, AGENTS_PER_CHUNK)
    parts = []
    for k, start in enumerate(starts):
        part = slice(start, start + AGENTS_PER_CHUNK)
        sub = progress.sub(k / len(starts), (k + 1) / len(starts)) if progress is not None else None
        parts.append(_animate_agents(db, plan_positions[part], plan_headings[part], plan_dt, shapes[part],
                                     height_at, fps, np.random.default_rng((seed, k)), sub))
    if not parts:
        frames = int(round((plan_positions.shape[1] - 1) * plan_dt * fps)) + 1
        return {"fps": np.float32(fps), "joint_names": np.array(JOINT_NAMES),
                "root_positions": np.zeros((0, frames, 3), np.float32),
                "joint_quaternions": np.zeros((0, frames, 24, 4), np.float32),
                "joint_positions": np.zeros((0, frames, 24, 3), np.float32),
                "body_shapes": np.zeros((0, BodyShape.SIZE), np.float32),
                "foot_contacts": np.zeros((0, frames, 4), bool)}
    out = {key: np.concatenate([p[key] for p in parts]) for key in parts[0] if key not in ("fps", "joint_names")}
    out.update(fps=parts[0]["fps"], joint_names=parts[0]["joint_names"])
    return out


def _animate_agents(db, plan_positions, plan_headings, plan_dt, shapes, height_at, fps, rng, progress) -> dict:
    scale = np.array([leg_length(s) for s in shapes]) / db.leg_length
    pos, head, frames = _resample_plan(plan_positions, plan_headings, plan_dt, db.fps, FUTURE_FRAMES[-1] + 1)
    quats, pelvis, contacts, idle, root, heading = _match_and_play(db, pos, head, frames, scale, rng, progress)

    offsets = np.stack([rest_offsets(s) for s in shapes])[:, None]
    joint_q, root_pos, fk, glob, ground = _body_in_world(quats, pelvis, root, heading, scale, offsets, height_at)
    if progress is not None:
        progress.report(0.75, "foot locking")
    _place_feet(joint_q, root_pos, fk, glob, ground, contacts, idle, offsets, scale, height_at)
    out_fps = float(fps)
    if out_fps != db.fps:
        root_pos, joint_q, picked = resample_motion(root_pos, joint_q, db.fps, out_fps)
        contacts = contacts[:, picked]
    if progress is not None:
        progress.report(0.9, "forward kinematics")
    positions = forward_kinematics(root_pos, joint_q, offsets)
    if progress is not None:
        progress.report(1.0, "motion done")
    return {
        "fps": np.float32(out_fps),
        "joint_names": np.array(JOINT_NAMES),
        "root_positions": root_pos.astype(np.float32),
        "joint_quaternions": joint_q.astype(np.float32),
        "joint_positions": positions.astype(np.float32),
        "body_shapes": np.stack([s.to_array() for s in shapes]).astype(np.float32),
        "foot_contacts": contacts,
    }
