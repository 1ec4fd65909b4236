"""The MuJoCo humanoid and world: shapes, joint mapping, terrain, obstacles, contacts."""
import mujoco
import numpy as np
import pytest

from trace_pace_addon.motion.body import BodyShape, rest_offsets
from trace_pace_addon.motion.database import load_database
from trace_pace_addon.motion.skeleton import forward_kinematics, rest_quaternions
from trace_pace_addon.pace.humanoid import (NUM_HINGES, hinge_angles, hinge_quaternions, joint_gains,
                                            pelvis_quaternion, root_quaternion, standalone_xml)
from trace_pace_addon.pace.world import HIT_FORCE, Obstacle3D, build_world
from trace_pace_addon.terrain import Heightfield

EXTREMES = [BodyShape(), BodyShape(height=1.4, girth=0.8, gender=0.0), BodyShape(height=2.1, girth=1.3, gender=1.0),
            BodyShape(height=1.6, leg_ratio=1.15, arm_ratio=0.85, shoulder_width=1.2, hip_width=0.8,
                      torso_ratio=0.85, head_size=1.2, foot_length=1.2)]


@pytest.mark.parametrize("shape", EXTREMES)
def test_extreme_bodies_build_and_simulate_without_nan(shape):
    model = mujoco.MjModel.from_xml_string(standalone_xml(shape))
    assert model.nu == NUM_HINGES and model.nq == 7 + NUM_HINGES
    assert model.body_subtreemass[1] == pytest.approx(shape.mass, rel=1e-3)
    data = mujoco.MjData(model)
    for _ in range(240):  # 2 s, PD holding the T-pose
        mujoco.mj_step(model, data)
    assert np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()
    assert data.xpos[1:, 2].min() > -0.05  # nothing sank through the ground


def test_gains_scale_with_mass():
    light, heavy = joint_gains(BodyShape(height=1.5)), joint_gains(BodyShape(height=2.0))
    assert np.all(heavy[0] > light[0])
    kp, kd = joint_gains(BodyShape())
    np.testing.assert_allclose(kd, kp / 10)
    assert kp[0] == pytest.approx(800 * BodyShape().mass / 77.0)  # left hip x


def test_mujoco_bodies_match_skeleton_forward_kinematics():
    shape = EXTREMES[3]
    world = build_world([shape])
    db = load_database()
    for q in (rest_quaternions(), db.quats[500], db.quats[4000]):
        world.set_state(0, [1.0, 2.0, 1.0], root_quaternion(q[0]), hinge_angles(q))
        mujoco.mj_kinematics(world.model, world.data)
        expected = forward_kinematics(np.array([1.0, 2.0, 1.0]), q, rest_offsets(shape))
        np.testing.assert_allclose(world.data.xpos[world.bodies[0]], expected, atol=1e-5)


def test_hinge_and_root_conversions_round_trip():
    q = load_database().quats[1000:1010]
    back = hinge_quaternions(hinge_angles(q))
    dots = np.abs(np.sum(back * q[:, 1:], axis=-1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-9)
    np.testing.assert_allclose(pelvis_quaternion(root_quaternion(q[:, 0])), q[:, 0], atol=1e-12)


def _ray_down(world, xy):
    geomid = np.zeros(1, np.int32)
    dist = mujoco.mj_ray(world.model, world.data, np.array([xy[0], xy[1], 50.0]), np.array([0.0, 0.0, -1.0]),
                         None, 1, -1, geomid)
    return 50.0 - dist, world.model.geom(int(geomid[0])).name


def test_terrain_heights_match_the_heightfield():
    rng = np.random.default_rng(0)
    x, y = np.meshgrid(np.arange(41) * 0.25, np.arange(31) * 0.25)
    heights = 0.3 * np.sin(x) + 0.2 * y + np.where(x > 6, 0.15, 0.0) + 0.02 * rng.random(x.shape)
    hf = Heightfield((-3.0, -2.0), 0.25, heights)
    world = build_world([BodyShape()], positions=[[50.0, 50.0, 0.0]], heightfield=hf)
    mujoco.mj_forward(world.model, world.data)
    for xy in [(-3.0, -2.0), (0.0, 0.0), (4.5, 3.25), (6.9, 5.5), (1.37, 2.11)]:
        z, name = _ray_down(world, xy)
        assert name == "terrain"
        assert z == pytest.approx(float(hf.height_at(np.array(xy))), abs=0.03)


def test_non_convex_obstacles_keep_their_notch():
    # An L-shaped footprint: its convex hull would fill the corner at (1.5, 1.5).
    ell = Obstacle3D([(0, 0), (3, 0), (3, 1), (1, 1), (1, 3), (0, 3)], height=1.5)
    world = build_world([BodyShape()], positions=[[10.0, 10.0, 0.0]], obstacles=[ell])
    mujoco.mj_forward(world.model, world.data)
    top, name = _ray_down(world, (0.5, 2.5))
    assert name.startswith("obstacle") and top == pytest.approx(1.5, abs=1e-6)
    ground, name = _ray_down(world, (1.5, 1.5))
    assert name == "floor" and ground == pytest.approx(0.0, abs=1e-6)


def test_obstacles_block_a_body_pushed_into_them():
    box = Obstacle3D([(1.0, -2.0), (2.0, -2.0), (2.0, 2.0), (1.0, 2.0)], height=2.0)
    world = build_world([BodyShape()], obstacles=[box])
    d = world.data
    pelvis = world.bodies[0, 0]
    for _ in range(240):  # 2 s of a strong shove towards +X
        d.xfrc_applied[pelvis, :3] = [600.0, 0.0, 0.0]
        mujoco.mj_step(world.model, d)
    assert np.isfinite(d.qpos).all()
    assert d.xpos[world.bodies[0], 0].max() < 1.05  # no body got into the box
    assert world.contacts().obstacle[0]


def test_contacts_tell_falls_agents_and_feet_apart():
    shapes = [BodyShape()] * 3
    # 0 and 1 stand in the T-pose 0.3 m apart (their arms cross); 2 lies face down far away.
    world = build_world(shapes, positions=[[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [5.0, 0.0, 0.0]])
    lie = np.array([np.sqrt(0.5), np.sqrt(0.5), 0.0, 0.0])
    world.set_state(2, [5.0, 0.0, 0.10], lie, np.zeros(NUM_HINGES))
    mujoco.mj_forward(world.model, world.data)
    c = world.contacts()
    np.testing.assert_array_equal(c.fallen, [False, False, True])
    np.testing.assert_array_equal(c.agent, [True, True, False])
    assert c.feet[:2, :2].all()  # heels down (toes rest exactly on z = 0)
    assert not c.obstacle.any()

    apart = build_world(shapes[:2], positions=[[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]], collide_agents=False)
    mujoco.mj_forward(apart.model, apart.data)
    assert not apart.contacts().agent.any()


def test_a_graze_is_weighed_apart_from_a_hit():
    # PACER ends an episode on contacts above 50 N: a hand resting 1 mm into a wall is a graze, 2 cm a hit.
    probe = build_world([BodyShape()])
    mujoco.mj_forward(probe.model, probe.data)
    own = np.flatnonzero(probe.geom_owner == 0)
    reach = float(np.max(probe.data.geom_xpos[own, 0] + probe.model.geom_size[own, 0]))
    forces = []
    for depth in (0.001, 0.02):
        wall = Obstacle3D([(reach - depth, -2.0), (reach + 1, -2.0), (reach + 1, 2.0), (reach - depth, 2.0)], 2.0)
        world = build_world([BodyShape()], obstacles=[wall])
        mujoco.mj_forward(world.model, world.data)
        c = world.contacts()
        forces.append(float(c.obstacle_force[0]))
        assert c.obstacle[0] == (forces[-1] > HIT_FORCE)
    assert 0.0 < forces[0] < HIT_FORCE < forces[1]


@pytest.mark.parametrize("cap_scales, level, most", [(False, 0.25, 2.0), (True, 0.25, 0.5), (True, 0.0, 0.0)])
def test_the_assist_cap_shrinks_with_the_level_when_asked(cap_scales, level, most):
    from trace_pace_addon.pace.env import GRAVITY, Tracker
    from trace_pace_addon.pace.reference import make_bank

    shapes = [BodyShape()]
    world = build_world(shapes)
    bank = make_bank(shapes, 1, np.random.default_rng(0), seconds=2.0)
    tracker = Tracker(world, bank, shapes, assist=level, cap_scales=cap_scales)
    tracker.place(np.array([0]), np.array([0]), np.array([0]))
    pos, quat, _, vel, angvel, _, _ = tracker.state()
    force = tracker._apply_assist(tracker.clip, tracker.frame, pos - [0.0, 0.0, 1.0], quat, vel, angvel)  # 1 m low
    weight = world.masses[0] * GRAVITY
    assert force[0] == pytest.approx(most * weight, rel=1e-6)
