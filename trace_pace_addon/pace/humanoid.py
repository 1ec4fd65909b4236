"""An SMPL-24 capsule humanoid for MuJoCo, built from any body shape, in PACER's joint layout.

Bodies follow `motion.skeleton` (24 SMPL joints, same order); the pelvis has a free joint and every other
body three hinges (x, y, z in the body frame, no limits), each driven by a position (PD) actuator with
PACER's gains scaled by body mass / 77 kg. Body frames are world-aligned in the rest T-pose (facing -Y,
soles on z = 0), so a skeleton joint rotation q (relative to its Y-up rest frame) becomes the MuJoCo body
rotation R0 q R0^-1 with R0 = skeleton.Y_UP_TO_Z_UP; `hinge_angles` turns that into the three hinge angles
(intrinsic XYZ, the order MuJoCo composes a body's joints in).

The XML is a fragment (one `<body>` tree plus its actuators) so that `world.py` can put many humanoids in
one model; every name carries a prefix.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..motion.body import BodyShape, capsule_radii, rest_joint_positions, segment_masses
from ..motion.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS, Y_UP_TO_Z_UP, quat_conj, quat_mul

NUM_HINGES = 3 * (NUM_JOINTS - 1)  # 69
REFERENCE_MASS = 77.0  # kg: the body PACER's gains were tuned for
TIMESTEP = 1.0 / 120.0  # physics; 1/60 diverges with these gains (reference/PACER.md)
CONTROL_HZ = 30
SUBSTEPS = int(round(1.0 / (TIMESTEP * CONTROL_HZ)))
ARMATURE = 0.02

# PACER's kp / kd per joint group (kd = kp / 10).
_KP = {"hip": 800, "knee": 800, "ankle": 800, "foot": 500, "spine1": 1000, "spine2": 1000, "spine3": 1000,
       "neck": 500, "head": 500, "collar": 500, "shoulder": 500, "elbow": 500, "wrist": 300, "hand": 300}
FOOT_BODIES = tuple(JOINT_NAMES.index(n) for n in ("left_ankle", "right_ankle", "left_foot", "right_foot"))
HAND_TOE_BODIES = tuple(JOINT_NAMES.index(n) for n in ("left_hand", "right_hand", "left_foot", "right_foot"))
_CHILD = {"spine3": "neck", "neck": "head", "pelvis": None}
_R0 = Y_UP_TO_Z_UP
HINGE_AXES = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # SMPL x, y, z in a rest body frame


def _group(name: str) -> str:
    return name.split("_", 1)[-1]


def joint_gains(shape: BodyShape) -> tuple[np.ndarray, np.ndarray]:
    """(69,) kp and kd for the hinges, in joint order x, y, z per body."""
    scale = shape.mass / REFERENCE_MASS
    kp = np.repeat([_KP[_group(n)] for n in JOINT_NAMES[1:]], 3) * scale
    return kp, kp / 10.0


def _first_child(j: int) -> int | None:
    name = JOINT_NAMES[j]
    if name in _CHILD:
        return JOINT_NAMES.index(_CHILD[name]) if _CHILD[name] else None
    children = [c for c in range(NUM_JOINTS) if PARENTS[c] == j]
    return children[0] if children else None


def _fmt(values) -> str:
    return " ".join(f"{v:.5g}" for v in np.ravel(values))


@dataclass(frozen=True)
class HumanoidSpec:
    """What the world and the controller need to know of one built humanoid."""

    prefix: str
    shape: BodyShape
    rest_positions: np.ndarray  # (24, 3) T-pose joints, world Z-up, soles on z = 0
    kp: np.ndarray
    kd: np.ndarray

    @property
    def body_names(self) -> list[str]:
        return [self.prefix + n for n in JOINT_NAMES]


def humanoid_xml(shape: BodyShape, prefix: str = "h0_", position=(0.0, 0.0, 0.0), contype: int = 2,
                 conaffinity: int = 1) -> tuple[str, str, HumanoidSpec]:
    """(body XML, actuator XML, spec) for one humanoid standing in the T-pose with its soles at `position`.

    contype / conaffinity are the collision bits of every geom of this humanoid (world.py picks them so
    that humanoids collide with the ground, obstacles and each other but not with themselves).
    """
    rest = rest_joint_positions(shape)
    radii = capsule_radii(shape)
    masses = segment_masses(shape)
    kp, kd = joint_gains(shape)
    collide = f'contype="{contype}" conaffinity="{conaffinity}"'

    def geoms(j: int) -> str:
        name = JOINT_NAMES[j]
        here = rest[j]
        r = radii[j]
        attrs = f'{collide} mass="{masses[j]:.5g}"'
        group = _group(name)
        if name == "pelvis":
            hips = rest[[JOINT_NAMES.index("left_hip"), JOINT_NAMES.index("right_hip")]] - here
            return f'<geom name="{prefix}{name}" type="capsule" fromto="{_fmt(hips)}" size="{r:.4g}" {attrs}/>'
        if group in ("head", "hand"):
            centre = np.zeros(3)
            if group == "hand":  # the palm sits beyond the hand joint
                centre = (here - rest[PARENTS[j]]) * 0.5
            else:
                centre = np.array([0.0, 0.0, 0.35 * r])
            return f'<geom name="{prefix}{name}" type="sphere" pos="{_fmt(centre)}" size="{r:.4g}" {attrs}/>'
        if group == "ankle":  # heel-to-toe-joint box, from the sole up to the ankle
            toe = rest[JOINT_NAMES.index(name.replace("ankle", "foot"))]
            half = np.array([1.5 * radii[j], 0.5 * (here[1] + 0.05 * shape.height / 1.75 - toe[1]), 0.5 * here[2]])
            centre = np.array([0.0, 0.5 * (0.05 * shape.height / 1.75 + toe[1] - here[1]), -0.5 * here[2]])
            return f'<geom name="{prefix}{name}" type="box" pos="{_fmt(centre)}" size="{_fmt(half)}" {attrs}/>'
        if group == "foot":  # toes
            length = 0.05 * shape.height / 1.75 * shape.foot_length
            half = np.array([1.5 * radii[JOINT_NAMES.index(name.replace("foot", "ankle"))], 0.5 * length, here[2]])
            centre = np.array([0.0, -0.5 * length, 0.0])
            return f'<geom name="{prefix}{name}" type="box" pos="{_fmt(centre)}" size="{_fmt(half)}" {attrs}/>'
        child = _first_child(j)
        end = rest[child] - here
        start = np.zeros(3)
        if group in ("hip", "shoulder", "elbow", "knee", "collar", "wrist"):
            start = end * 0.08  # leave the joint itself free so neighbouring capsules do not overlap much
        return (f'<geom name="{prefix}{name}" type="capsule" fromto="{_fmt(start)} {_fmt(end * 0.92)}" '
                f'size="{r:.4g}" {attrs}/>')

    def body(j: int, indent: str) -> str:
        name = JOINT_NAMES[j]
        offset = rest[j] - (rest[PARENTS[j]] if j else -np.asarray(position, float))
        lines = [f'{indent}<body name="{prefix}{name}" pos="{_fmt(offset)}">']
        if j == 0:
            lines.append(f'{indent}  <freejoint name="{prefix}root"/>')
        else:
            for axis, vec in zip("xyz", HINGE_AXES):
                lines.append(f'{indent}  <joint name="{prefix}{name}_{axis}" type="hinge" axis="{_fmt(vec)}" '
                             f'armature="{ARMATURE}"/>')
        lines.append(f"{indent}  {geoms(j)}")
        for c in range(NUM_JOINTS):
            if PARENTS[c] == j:
                lines.append(body(c, indent + "  "))
        lines.append(f"{indent}</body>")
        return "\n".join(lines)

    actuators = "\n".join(
        f'<position name="{prefix}{JOINT_NAMES[1 + i // 3]}_{"xyz"[i % 3]}" joint="{prefix}{JOINT_NAMES[1 + i // 3]}_'
        f'{"xyz"[i % 3]}" kp="{kp[i]:.5g}" kv="{kd[i]:.5g}"/>' for i in range(NUM_HINGES))
    spec = HumanoidSpec(prefix=prefix, shape=shape, rest_positions=rest, kp=kp, kd=kd)
    return body(0, "    "), actuators, spec


def standalone_xml(shape: BodyShape = BodyShape()) -> str:
    """A complete model: one humanoid on a ground plane (for tests and quick looks)."""
    body, actuators, _ = humanoid_xml(shape)
    return f"""<mujoco model="humanoid">
  <option timestep="{TIMESTEP:.6g}" integrator="implicitfast"/>
  <worldbody>
    <geom name="ground" type="plane" size="0 0 1" contype="1" conaffinity="2"/>
{body}
  </worldbody>
  <actuator>
{actuators}
  </actuator>
</mujoco>"""


# ---------------------------------------------------------------- skeleton <-> MuJoCo coordinates


def _to_scipy(q: np.ndarray) -> Rotation:
    return Rotation.from_quat(np.asarray(q)[..., [1, 2, 3, 0]].reshape(-1, 4))


def hinge_angles(joint_quaternions: np.ndarray) -> np.ndarray:
    """(..., 24, 4) skeleton joint quaternions -> (..., 69) hinge angles (joints 1..23, x y z each)."""
    q = np.asarray(joint_quaternions, dtype=float)[..., 1:, :]
    euler = _to_scipy(q).as_euler("XYZ")
    return euler.reshape(q.shape[:-2] + (NUM_HINGES,))


def hinge_quaternions(angles: np.ndarray) -> np.ndarray:
    """Inverse of `hinge_angles`: (..., 69) -> (..., 23, 4) skeleton joint quaternions of joints 1..23."""
    angles = np.asarray(angles, dtype=float)
    lead = angles.shape[:-1]
    q = Rotation.from_euler("XYZ", angles.reshape(-1, 3)).as_quat()[:, [3, 0, 1, 2]]
    return q.reshape(lead + (NUM_JOINTS - 1, 4))


def root_quaternion(q_pelvis: np.ndarray) -> np.ndarray:
    """Skeleton pelvis quaternion (world, includes R0) -> MuJoCo free-joint quaternion (w, x, y, z)."""
    return quat_mul(np.asarray(q_pelvis, float), quat_conj(np.broadcast_to(_R0, np.shape(q_pelvis))))


def pelvis_quaternion(root_q: np.ndarray) -> np.ndarray:
    """Inverse of `root_quaternion`."""
    return quat_mul(np.asarray(root_q, float), np.broadcast_to(_R0, np.shape(root_q)))
