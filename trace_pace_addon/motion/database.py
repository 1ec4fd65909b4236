"""Motion-matching database built from the retargeted (and mirrored) mocap clips.

Every frame stores its pose relative to a smoothed ground "root" (position and heading under the
pelvis), the root's velocity, foot contacts, and a feature vector used for search: the future root
path (+0.33, +0.67, +1.0 s) and headings in the current root frame, both ankles' positions and
velocities, the pelvis velocity, and a standing flag. Saved as a plain .npz (no pickle).

Build:  python -m trace_pace_addon.motion.database --mocap ../shared/mocap --out assets/motion/motion_db.npz
"""

from __future__ import annotations

import argparse
import csv
import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.ndimage import binary_opening, gaussian_filter1d

from .body import BodyShape, leg_length, rest_joint_positions, rest_offsets
from .skeleton import JOINT_NAMES, forward_kinematics, quat_about_z, quat_mul, quat_rotate

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_PATH = REPO_ROOT / "assets" / "motion" / "motion_db.npz"
FPS = 30.0
FUTURE_FRAMES = (10, 20, 30)
FEET = (JOINT_NAMES.index("left_ankle"), JOINT_NAMES.index("right_ankle"))
TOES = (JOINT_NAMES.index("left_foot"), JOINT_NAMES.index("right_foot"))
# Feature layout: name -> (slice, weight). Weights trade path following against pose continuity.
FEATURE_GROUPS = {
    "future_positions": (slice(0, 6), 1.0),
    "future_directions": (slice(6, 12), 1.0),
    "foot_positions": (slice(12, 18), 0.75),
    "foot_velocities": (slice(18, 24), 1.0),
    "hip_velocity": (slice(24, 27), 1.0),
    "standing": (slice(27, 28), 3.0),
}
NUM_FEATURES = 28
TRAJECTORY = slice(0, 12)
POSE = slice(12, 27)
STANDING = 27


def rotate_2d(v: np.ndarray, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def heading_of(q_pelvis: np.ndarray) -> np.ndarray:
    """World heading (radians from +X) of the pelvis' forward axis (SMPL +Z)."""
    fwd = quat_rotate(q_pelvis, np.array([0.0, 0.0, 1.0]))
    return np.arctan2(fwd[..., 1], fwd[..., 0])


@dataclass
class MotionDatabase:
    quats: np.ndarray            # (M, 24, 4); joint 0 is the pelvis relative to the root heading
    pelvis_offset: np.ndarray    # (M, 3) pelvis in the root frame (x forward-left plane, z height)
    root_velocity: np.ndarray    # (M, 2) m/s in the root frame
    yaw_rate: np.ndarray         # (M,) rad/s
    contacts: np.ndarray         # (M, 4) bool: left ankle, right ankle, left toe, right toe
    features: np.ndarray         # (M, 28) normalised and weighted
    feature_mean: np.ndarray     # (28,)
    feature_scale: np.ndarray    # (28,) weight / std
    valid: np.ndarray            # (M,) frames with a full second of future in their clip
    standing: np.ndarray         # (M,) bool
    clip_index: np.ndarray       # (M,)
    clip_names: np.ndarray       # (C,) str
    body_shape: np.ndarray       # (10,) the body the clips were retargeted to
    fps: float = FPS

    @property
    def leg_length(self) -> float:
        return leg_length(BodyShape.from_array(self.body_shape))

    def normalise(self, raw: np.ndarray) -> np.ndarray:
        return (raw - self.feature_mean) * self.feature_scale

    def save(self, path: Path) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            path, quats=self.quats.astype(np.float16), pelvis_offset=self.pelvis_offset.astype(np.float32),
            root_velocity=self.root_velocity.astype(np.float32), yaw_rate=self.yaw_rate.astype(np.float32),
            contacts=self.contacts, features=self.features.astype(np.float32),
            feature_mean=self.feature_mean, feature_scale=self.feature_scale, valid=self.valid,
            standing=self.standing, clip_index=self.clip_index.astype(np.int16), clip_names=self.clip_names,
            body_shape=self.body_shape, fps=np.array(self.fps))


@functools.lru_cache(maxsize=4)
def load_database(path=None) -> MotionDatabase:
    path = Path(path) if path else DEFAULT_PATH
    if not path.exists():
        raise FileNotFoundError(f"motion database {path} not found; build it with "
                                "python -m trace_pace_addon.motion.database --mocap ../shared/mocap")
    from ..assets_check import verify_asset
    from ..errors import UNREADABLE, unreadable_asset
    verify_asset(path)
    try:
        return _read_database(path)
    except UNREADABLE as e:
        raise unreadable_asset("motion database", path, e, "restore it (git checkout assets/motion) or rebuild "
                               "it with python -m trace_pace_addon motion build-db") from None


def _read_database(path: Path) -> MotionDatabase:
    with np.load(path, allow_pickle=False) as data:
        quats = data["quats"].astype(np.float64)
        return MotionDatabase(
            quats=quats / np.linalg.norm(quats, axis=-1, keepdims=True),
            pelvis_offset=data["pelvis_offset"].astype(np.float64),
            root_velocity=data["root_velocity"].astype(np.float64),
            yaw_rate=data["yaw_rate"].astype(np.float64), contacts=data["contacts"], features=data["features"],
            feature_mean=data["feature_mean"], feature_scale=data["feature_scale"], valid=data["valid"],
            standing=data["standing"], clip_index=data["clip_index"].astype(np.int64), clip_names=data["clip_names"],
            body_shape=data["body_shape"], fps=float(data["fps"]))


# --- building -------------------------------------------------------------------------------------

def _contacts(pos: np.ndarray, joint: int, height: float, fps: float) -> np.ndarray:
    """Joint near the floor and nearly still; contacts shorter than three frames are dropped."""
    z = pos[:, joint, 2]
    speed = np.linalg.norm(np.gradient(pos[:, joint, :2], axis=0), axis=-1) * fps
    return binary_opening((z < height) & (speed < 0.6), np.ones(3))


def clip_frames(motion, shape: BodyShape) -> dict:
    """Per-frame database rows (unnormalised features) for one clip on body ``shape``."""
    fps = motion.fps
    pos = forward_kinematics(motion.root_positions, motion.joint_quaternions, rest_offsets(shape))
    rest = rest_joint_positions(shape)
    # Put the floor where the toes rest: CMU's floor is a few centimetres off.
    lowest_toe = np.percentile(pos[:, TOES, 2].min(axis=1), 5)
    floor = lowest_toe - rest[TOES[0], 2]
    pos[..., 2] -= floor
    pelvis = motion.root_positions - [0.0, 0.0, floor]

    sigma = 0.15 * fps  # smooth away the gait's sway from the root path and heading
    root = gaussian_filter1d(pelvis[:, :2], sigma, axis=0, mode="nearest")
    heading = heading_of(motion.joint_quaternions[:, 0])
    fwd = gaussian_filter1d(np.stack([np.cos(heading), np.sin(heading)], -1), sigma, axis=0, mode="nearest")
    heading = np.arctan2(fwd[:, 1], fwd[:, 0])
    frames = len(root)

    rel_pelvis = np.concatenate([rotate_2d(pelvis[:, :2] - root, -heading), pelvis[:, 2:]], axis=-1)
    quats = motion.joint_quaternions.copy()
    quats[:, 0] = quat_mul(quat_about_z(-heading), quats[:, 0])
    step = np.diff(root, axis=0, append=root[-1:] + (root[-1:] - root[-2:-1]))
    root_velocity = rotate_2d(step, -heading) * fps
    yaw_rate = np.angle(np.exp(1j * np.diff(heading, append=2 * heading[-1] - heading[-2]))) * fps

    feats = np.zeros((frames, NUM_FEATURES))
    future = np.minimum(np.arange(frames)[:, None] + np.array(FUTURE_FRAMES), frames - 1)
    feats[:, 0:6] = rotate_2d(root[future] - root[:, None], -heading[:, None]).reshape(frames, 6)
    rel_heading = heading[future] - heading[:, None]
    feats[:, 6:12] = np.stack([np.cos(rel_heading), np.sin(rel_heading)], -1).reshape(frames, 6)
    feet = pos[:, FEET]
    foot_rel = np.concatenate([rotate_2d(feet[..., :2] - root[:, None], -heading[:, None]), feet[..., 2:]], -1)
    feats[:, 12:18] = foot_rel.reshape(frames, 6)
    foot_vel = np.gradient(feet, axis=0) * fps
    foot_vel = np.concatenate([rotate_2d(foot_vel[..., :2], -heading[:, None]), foot_vel[..., 2:]], -1)
    feats[:, 18:24] = foot_vel.reshape(frames, 6)
    hip_vel = np.gradient(pelvis, axis=0) * fps
    feats[:, 24:27] = np.concatenate([rotate_2d(hip_vel[:, :2], -heading), hip_vel[:, 2:]], -1)
    root_speed = np.linalg.norm(root_velocity, axis=-1)
    moved = np.linalg.norm(root[future[:, -1]] - root, axis=-1)
    standing = (gaussian_filter1d(root_speed, 3) < 0.15) & (moved < 0.15)
    feats[:, STANDING] = standing

    ankle_h, toe_h = rest[FEET[0], 2], rest[TOES[0], 2]
    contacts = np.stack([_contacts(pos, FEET[0], ankle_h + 0.035, fps), _contacts(pos, FEET[1], ankle_h + 0.035, fps),
                         _contacts(pos, TOES[0], toe_h + 0.03, fps), _contacts(pos, TOES[1], toe_h + 0.03, fps)], -1)
    valid = np.arange(frames) + FUTURE_FRAMES[-1] < frames
    return dict(quats=quats, pelvis_offset=rel_pelvis, root_velocity=root_velocity, yaw_rate=yaw_rate,
                contacts=contacts, features=feats, valid=valid, standing=standing)


def read_clip_list(mocap_dir: Path):
    with open(Path(mocap_dir) / "clips.csv", newline="") as f:
        return [(row["bvh_file"], row["tpose_frame0"] == "True") for row in csv.DictReader(f)]


def build_database(mocap_dir, shape: BodyShape = BodyShape(), clips=None, progress=None) -> MotionDatabase:
    """Retarget, mirror and featurise the clips listed in ``clips.csv`` (or ``clips``: [(file, has_tpose)])."""
    from .retarget import load_clip, mirror  # bvhio is needed only to build, not to animate

    clips = clips if clips is not None else read_clip_list(mocap_dir)
    rows, names = [], []
    for i, (file, has_tpose) in enumerate(clips):
        if progress is not None:
            progress.report(i / len(clips), f"retargeting {file}")
        motion = load_clip(Path(mocap_dir) / file, drop_first_frame=has_tpose, shape=shape)
        stem = Path(file).stem
        for name, m in ((stem, motion), (stem + "_mirror", mirror(motion))):
            row = clip_frames(m, shape)
            row["clip_index"] = np.full(len(row["valid"]), len(names))
            names.append(name)
            rows.append(row)
    cat = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    valid_feats = cat["features"][cat["valid"]]
    mean = valid_feats.mean(axis=0)
    scale = np.ones(NUM_FEATURES)
    for sl, weight in FEATURE_GROUPS.values():
        std = valid_feats[:, sl].std(axis=0).mean()
        scale[sl] = weight / max(std, 1e-6)
    mean[STANDING] = 0.0
    scale[STANDING] = FEATURE_GROUPS["standing"][1]  # a 0/1 flag: one unit of mismatch costs its weight
    return MotionDatabase(
        quats=cat["quats"], pelvis_offset=cat["pelvis_offset"], root_velocity=cat["root_velocity"],
        yaw_rate=cat["yaw_rate"], contacts=cat["contacts"], features=((cat["features"] - mean) * scale),
        feature_mean=mean, feature_scale=scale, valid=cat["valid"], standing=cat["standing"],
        clip_index=cat["clip_index"], clip_names=np.array(names), body_shape=shape.to_array(), fps=FPS)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Build the motion-matching database from BVH mocap clips.")
    parser.add_argument("--mocap", default=str(REPO_ROOT.parent / "shared" / "mocap"),
                        help="folder with clips.csv and the BVH files (default: ../shared/mocap)")
    parser.add_argument("--out", default=str(DEFAULT_PATH))
    args = parser.parse_args(argv)
    db = build_database(args.mocap)
    db.save(Path(args.out))
    from ..assets_check import update_checksums
    update_checksums(Path(args.out).parent)  # a database built into assets/ passes verify_asset on load
    print(f"{len(db.valid)} frames from {len(db.clip_names)} clips (with mirrors) -> {args.out} "
          f"({Path(args.out).stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
