"""A MuJoCo world: terrain, static obstacles and many humanoids in one model, with index tables.

Everything lives in one model so that a crowd is stepped by one `mj_step` and bodies collide with each
other. Collision bits: bit 0 is the static world; humanoid k owns bit 1 + k % 30 and collides with
everything but its own bit, so humanoids meet the world and each other but never themselves (self-collision
costs 20-35% of the step, reference/PACER.md). Training worlds keep humanoids apart (`collide_agents=False`).

Terrain: a `terrain.Heightfield` becomes a MuJoCo hfield with the same vertices (rows along +Y, columns
along +X, both MuJoCo's and ours); a plane at its lowest height catches anything beyond its edges.
Obstacles: footprints are split into triangles by a constrained Delaunay triangulation (so a non-convex
footprint keeps its shape; MuJoCo collides with the convex hull of each mesh), each extruded to its height.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import mujoco
import numpy as np
import shapely

from ..motion.body import BodyShape
from ..motion.skeleton import JOINT_NAMES, NUM_JOINTS
from ..terrain import Heightfield
from .humanoid import FOOT_BODIES, NUM_HINGES, TIMESTEP, HumanoidSpec, humanoid_xml

WORLD_BIT = 1
TERRAIN, OBSTACLE = -1, -2  # geom_owner of static geoms
HIT_FORCE = 50.0  # N: PACER's threshold for a contact that ends an episode; lighter touches are grazes
_HUMANOID_BITS = 30
_ALL_BITS = (1 << (_HUMANOID_BITS + 1)) - 1


@dataclass
class Obstacle3D:
    polygon: Sequence[Sequence[float]]  # XY footprint, any simple polygon
    height: float


@dataclass
class World:
    model: mujoco.MjModel
    data: mujoco.MjData
    humanoids: list[HumanoidSpec]
    heightfield: Heightfield
    root_qpos: np.ndarray      # (N,) address of each free joint in qpos (7 values)
    root_qvel: np.ndarray      # (N,) address in qvel (6 values)
    hinge_qpos: np.ndarray     # (N, 69) qpos address of every hinge, in skeleton order
    hinge_qvel: np.ndarray     # (N, 69)
    actuators: np.ndarray      # (N, 69) ctrl index of every hinge's actuator
    bodies: np.ndarray         # (N, 24) body ids in skeleton order
    geom_owner: np.ndarray     # (ngeom,) humanoid of each geom, TERRAIN or OBSTACLE for static ones
    geom_joint: np.ndarray     # (ngeom,) skeleton joint of each humanoid geom, -1 for the world
    masses: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,) kg
    agents_collide: bool = True  # whether humanoids collide with one another (training worlds: apart)

    @property
    def size(self) -> int:
        return len(self.humanoids)

    def set_state(self, k, root_pos, root_quat, hinges, root_vel=None, root_angvel=None, hinge_vel=None):
        """Place humanoid k (world root position, MuJoCo root quaternion, 69 hinge angles, velocities)."""
        qpos, qvel = self.data.qpos, self.data.qvel
        a, v = self.root_qpos[k], self.root_qvel[k]
        qpos[a:a + 3] = root_pos
        qpos[a + 3:a + 7] = root_quat
        qpos[self.hinge_qpos[k]] = hinges
        qvel[v:v + 3] = 0.0 if root_vel is None else root_vel
        qvel[v + 3:v + 6] = 0.0 if root_angvel is None else root_angvel
        qvel[self.hinge_qvel[k]] = 0.0 if hinge_vel is None else hinge_vel

    def contacts(self) -> "Contacts":
        """Who touches what this step (see `Contacts`)."""
        n = self.size
        result = Contacts(np.zeros(n, bool), np.zeros(n), np.zeros(n), np.zeros((n, 4), bool))
        ncon = self.data.ncon
        if ncon == 0:
            return result
        geoms = self.data.contact.geom[:ncon]
        owner = self.geom_owner[geoms]
        joint = self.geom_joint[geoms]
        force = self._normal_forces(owner)
        for side in (0, 1):
            mine = owner[:, side] >= 0
            other = owner[:, 1 - side]
            foot = np.isin(joint[:, side], FOOT_BODIES)
            on_ground = mine & (other == TERRAIN)
            result.fallen[owner[on_ground & ~foot, side]] = True
            hit = mine & (other == OBSTACLE)
            np.maximum.at(result.obstacle_force, owner[hit, side], force[hit])
            met = mine & (other >= 0) & (other != owner[:, side])
            np.maximum.at(result.agent_force, owner[met, side], force[met])
            for i, body in enumerate(FOOT_BODIES):
                result.feet[owner[on_ground & (joint[:, side] == body), side], i] = True
        return result

    def _normal_forces(self, owner: np.ndarray) -> np.ndarray:
        """Normal force (N) of each contact between a humanoid and an obstacle or another humanoid; 0 for
        contacts with the terrain, which `contacts` does not weigh."""
        force = np.zeros(len(owner))
        wrench = np.zeros(6)
        for i in np.flatnonzero((owner.max(axis=1) >= 0) & (owner.min(axis=1) != TERRAIN)):
            mujoco.mj_contactForce(self.model, self.data, int(i), wrench)
            force[i] = abs(wrench[0])
        return force


@dataclass
class Contacts:
    """Per humanoid (N,): a non-foot body touches the terrain (a fall); the largest normal force (N) on it
    from an obstacle and from other humanoids; feet (N, 4): left ankle, right ankle, left toe, right toe on
    the terrain. `obstacle` and `agent` say whether that force exceeds `HIT_FORCE`."""

    fallen: np.ndarray
    obstacle_force: np.ndarray
    agent_force: np.ndarray
    feet: np.ndarray

    @property
    def obstacle(self) -> np.ndarray:
        return self.obstacle_force > HIT_FORCE

    @property
    def agent(self) -> np.ndarray:
        return self.agent_force > HIT_FORCE


def _hfield_xml(hf: Heightfield) -> tuple[str, str, float]:
    rows, cols = hf.heights.shape
    low = float(hf.heights.min())
    if rows < 2 or cols < 2:
        return "", "", low
    span = max(float(hf.heights.max()) - low, 1e-3)
    rx, ry = 0.5 * (cols - 1) * hf.cell, 0.5 * (rows - 1) * hf.cell
    cx, cy = hf.origin[0] + rx, hf.origin[1] + ry
    asset = f'<hfield name="terrain" nrow="{rows}" ncol="{cols}" size="{rx:.6g} {ry:.6g} {span:.6g} 0.5"/>'
    geom = (f'<geom name="terrain" type="hfield" hfield="terrain" pos="{cx:.6g} {cy:.6g} {low:.6g}" '
            f'contype="{WORLD_BIT}" conaffinity="0"/>')
    return asset, geom, low


def _obstacle_xml(obstacles: Sequence[Obstacle3D], hf: Heightfield) -> tuple[str, str]:
    assets, geoms = [], []
    for i, ob in enumerate(obstacles):
        poly = shapely.Polygon(ob.polygon)
        triangles = shapely.get_parts(shapely.constrained_delaunay_triangles(poly))
        base = float(hf.height_at(np.asarray(ob.polygon, float)).min()) - 0.5
        top = float(hf.height_at(np.asarray(poly.centroid.coords[0])[None])[0]) + ob.height
        for t, tri in enumerate(triangles):
            xy = np.asarray(tri.exterior.coords)[:3]
            verts = np.concatenate([np.c_[xy, np.full(3, base)], np.c_[xy, np.full(3, top)]])
            name = f"obstacle{i}_{t}"
            assets.append(f'<mesh name="{name}" vertex="{" ".join(f"{v:.6g}" for v in verts.ravel())}"/>')
            geoms.append(f'<geom name="{name}" type="mesh" mesh="{name}" contype="{WORLD_BIT}" conaffinity="0" '
                         f'rgba="0.6 0.5 0.4 1"/>')
    return "\n    ".join(assets), "\n    ".join(geoms)


def build_world(shapes: Sequence[BodyShape], positions: Optional[np.ndarray] = None,
                heightfield: Optional[Heightfield] = None, obstacles: Sequence[Obstacle3D] = (),
                collide_agents: bool = True) -> World:
    """A world with one humanoid per shape, each standing (T-pose) with its soles at `positions` (N, 3)."""
    heightfield = heightfield or Heightfield.flat()
    n = len(shapes)
    positions = np.zeros((n, 3)) if positions is None else np.asarray(positions, float)
    hasset, hgeom, low = _hfield_xml(heightfield)
    oasset, ogeom = _obstacle_xml(obstacles, heightfield)
    bodies, actuators, specs = [], [], []
    for k, shape in enumerate(shapes):
        bit = 1 << (1 + k % _HUMANOID_BITS)
        affinity = (_ALL_BITS & ~bit) if collide_agents else WORLD_BIT
        body, act, spec = humanoid_xml(shape, f"h{k}_", positions[k], contype=bit, conaffinity=affinity)
        bodies.append(body)
        actuators.append(act)
        specs.append(spec)
    xml = f"""<mujoco model="crowd">
  <option timestep="{TIMESTEP:.6g}" integrator="implicitfast"/>
  <size memory="{64 + 8 * n}M"/>
  <asset>
    {hasset}
    {oasset}
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1" pos="0 0 {low:.6g}" contype="{WORLD_BIT}" conaffinity="0"/>
    {hgeom}
    {ogeom}
{chr(10).join(bodies)}
  </worldbody>
  <actuator>
{chr(10).join(actuators)}
  </actuator>
</mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    if hasset:
        h = heightfield.heights
        span = model.hfield_size[0, 2]
        model.hfield_data[:] = ((h - h.min()) / span).ravel()
    return _index(model, specs, heightfield, collide_agents)


def _index(model: mujoco.MjModel, specs: list[HumanoidSpec], hf: Heightfield, collide_agents: bool) -> World:
    hinge_names = [f"{JOINT_NAMES[1 + i // 3]}_{'xyz'[i % 3]}" for i in range(NUM_HINGES)]
    joint_id = lambda name: model.joint(name).id  # noqa: E731
    root = np.array([joint_id(s.prefix + "root") for s in specs], dtype=int)
    hinges = np.array([[joint_id(s.prefix + h) for h in hinge_names] for s in specs], dtype=int).reshape(-1, NUM_HINGES)
    bodies = np.array([[model.body(s.prefix + j).id for j in JOINT_NAMES] for s in specs], dtype=int)
    bodies = bodies.reshape(-1, NUM_JOINTS)
    actuators = np.array([[model.actuator(s.prefix + h).id for h in hinge_names] for s in specs], dtype=int)
    geom_owner = np.full(model.ngeom, TERRAIN)
    for g in range(model.ngeom):
        if model.geom(g).name.startswith("obstacle"):
            geom_owner[g] = OBSTACLE
    geom_joint = np.full(model.ngeom, -1)
    for k in range(len(specs)):
        for j in range(NUM_JOINTS):
            mine = model.geom_bodyid == bodies[k, j]
            geom_owner[mine] = k
            geom_joint[mine] = j
    masses = np.array([model.body_subtreemass[b[0]] for b in bodies]) if len(specs) else np.zeros(0)
    return World(model=model, data=mujoco.MjData(model), humanoids=specs, heightfield=hf,
                 root_qpos=model.jnt_qposadr[root], root_qvel=model.jnt_dofadr[root],
                 hinge_qpos=model.jnt_qposadr[hinges], hinge_qvel=model.jnt_dofadr[hinges],
                 actuators=actuators.reshape(-1, NUM_HINGES), bodies=bodies, geom_owner=geom_owner,
                 geom_joint=geom_joint, masses=masses, agents_collide=collide_agents)
