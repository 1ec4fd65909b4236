"""The PACER-observation student: its observation, the teacher's labels, and a tiny distillation run."""
import csv
import json

import numpy as np
import pytest
import torch

from trace_pace_addon.motion.body import BodyShape
from trace_pace_addon.pace.env import Tracker
from trace_pace_addon.pace.follow import load_tracker
from trace_pace_addon.pace.reference import make_bank
from trace_pace_addon.pace.student import (AGENT_RADIUS, CROWD_OBS_SIZE, GRID_POINTS, HEIGHT_CLIP, OBS_SIZE, SELF_SIZE,
                                           Student, StudentConfig, crowd_map, distil, height_map, load_student,
                                           residual_actions, student_observation, teacher_targets)
from trace_pace_addon.pace.value import trajectory_observation
from trace_pace_addon.pace.world import build_world
from trace_pace_addon.terrain import Heightfield

SLOPE = 0.1  # rise per metre along +x


def _ramp_tracker():
    hf = Heightfield((-20.0, -20.0), 0.25, SLOPE * (-20.0 + 0.25 * np.arange(161))[None, :].repeat(161, 0))
    shapes = [BodyShape(), BodyShape(height=1.6)]
    bank = make_bank(shapes, 1, np.random.default_rng(1), seconds=4.0, max_speed=1.5, height_at=hf.height_at)
    world = build_world(shapes, heightfield=hf, collide_agents=False)
    tracker = Tracker(world, bank, shapes, assist=0.4)
    tracker.place(np.arange(2), np.arange(2), np.array([10, 30]))
    return tracker


def test_the_observation_holds_self_state_plan_and_a_heading_aligned_height_map():
    tracker = _ramp_tracker()
    teacher = tracker.observe()
    obs = student_observation(tracker)
    assert obs.shape == (2, OBS_SIZE) and np.isfinite(obs).all()
    np.testing.assert_allclose(obs[:, :SELF_SIZE], teacher[:, :SELF_SIZE])
    points, heights = trajectory_observation(tracker)
    np.testing.assert_allclose(obs[:, SELF_SIZE + 11:SELF_SIZE + 31], points.reshape(2, -1), atol=1e-5)
    np.testing.assert_allclose(obs[:, SELF_SIZE + 31:SELF_SIZE + 41], heights, atol=1e-5)
    # On a plane rising along +x, a cell's height is the slope times its world x offset from the pelvis.
    pos, quat = tracker.state()[:2]
    from trace_pace_addon.pace.env import heading_of_root
    heading = heading_of_root(quat)
    world_dx = np.cos(heading)[:, None] * GRID_POINTS[:, 0] - np.sin(heading)[:, None] * GRID_POINTS[:, 1]
    np.testing.assert_allclose(height_map(tracker), SLOPE * world_dx, atol=1e-6)
    np.testing.assert_allclose(obs[:, -len(GRID_POINTS):], SLOPE * world_dx, atol=1e-5)


def _pair(collide: bool):
    """Two bodies on flat ground, the second moved 1 m ahead of the first and given a velocity."""
    shapes = [BodyShape(), BodyShape(height=1.6)]
    bank = make_bank(shapes, 1, np.random.default_rng(1), seconds=4.0, max_speed=1.5)
    world = build_world(shapes, collide_agents=collide)
    tracker = Tracker(world, bank, shapes, assist=0.4)
    tracker.place(np.arange(2), np.arange(2), np.array([10, 30]))
    from trace_pace_addon.pace.env import heading_of_root
    pos, quat = tracker.state()[:2]
    h = heading_of_root(quat)[0]
    d = world.data
    d.qpos[world.root_qpos[1] + np.arange(2)] = pos[0, :2] + [np.cos(h), np.sin(h)]
    d.qvel[world.root_qvel[1] + np.arange(3)] = [0.3, -1.1, 0.0]
    return tracker, h


def test_the_crowd_map_paints_the_bodies_a_body_can_meet_with_their_velocity():
    tracker, h = _pair(collide=True)
    maps = crowd_map(tracker)
    g = len(GRID_POINTS)
    assert maps.shape == (2, 3 * g)
    on = np.linalg.norm(GRID_POINTS - [1.0, 0.0], axis=1) < AGENT_RADIUS  # 1 m ahead, in body 0's frame
    assert on.sum() >= 4
    heights, vx, vy = maps[0, :g], maps[0, g:2 * g], maps[0, 2 * g:]
    np.testing.assert_allclose(heights[on], HEIGHT_CLIP)  # a 1.6 m body reads as the clipped top
    np.testing.assert_allclose(heights[~on], height_map(tracker)[0, ~on])
    c, s = np.cos(h), np.sin(h)
    np.testing.assert_allclose(vx[on], c * 0.3 + s * -1.1, atol=1e-9)
    np.testing.assert_allclose(vy[on], -s * 0.3 + c * -1.1, atol=1e-9)
    assert (vx[~on] == 0).all() and (vy[~on] == 0).all()
    assert student_observation(tracker, crowd=True).shape == (2, CROWD_OBS_SIZE)
    # bodies that cannot touch (training worlds that keep them apart) are not painted
    apart, _ = _pair(collide=False)
    np.testing.assert_array_equal(crowd_map(apart), np.concatenate([height_map(apart), np.zeros((2, 2 * g))], 1))


def test_a_student_knows_whether_it_sees_the_crowd_map(tmp_path):
    with pytest.raises(ValueError, match=f"with the crowd map observes {CROWD_OBS_SIZE} values, not {OBS_SIZE}"):
        Student(OBS_SIZE, crowd_map=True)
    from trace_pace_addon.pace.student import _save
    crowd = Student(CROWD_OBS_SIZE, hidden=(16,), crowd_map=True)
    _save(crowd, torch.optim.Adam(crowd.parameters()), {"epoch": 0, "samples": 0, "seconds": 0.0},
          StudentConfig(hidden=[16]), {"assist": 0.5, "assist_cap_scales": True}, tmp_path)
    assert load_student(tmp_path / "student.pt")[0].crowd_map
    old = Student(hidden=(16,))  # a file from before the crowd map: no "crowd_map" in its config
    config = {k: v for k, v in old.config().items() if k != "crowd_map"}
    torch.save({"model": old.state_dict(), "student": config}, tmp_path / "old.pt")
    assert not load_student(tmp_path / "old.pt")[0].crowd_map


def test_the_teachers_labels_replayed_as_targets_drive_the_bodies_as_the_teacher_does():
    teacher, _ = load_tracker(None)
    a, b = _ramp_tracker(), _ramp_tracker()
    for _ in range(5):
        with torch.no_grad():
            action = teacher.act(torch.from_numpy(a.observe()), deterministic=True).numpy()
        residual = residual_actions(b, teacher_targets(b, teacher, b.observe()))
        with torch.no_grad():  # b's own teacher action: the labels are exactly its residual, as PD targets
            own = teacher.act(torch.from_numpy(b.observe()), deterministic=True).numpy()
        np.testing.assert_allclose(residual, np.clip(own, -4, 4), atol=1e-5)
        a.advance(action)
        b.advance(residual)
    # MuJoCo's iterative contact solver turns float rounding into ~1e-4 rad; a wrong label would be far off.
    np.testing.assert_allclose(a.state()[2], b.state()[2], atol=1e-2)


def test_a_tiny_distillation_runs_checkpoints_resumes_and_learns(tmp_path):
    config = StudentConfig(workers=1, envs_per_worker=2, clips_per_body=1, terrain_tiles=0, steps_per_epoch=8,
                           teacher_epochs=3, buffer=1000, updates_per_epoch=30, batch=64, hidden=[64, 64],
                           total_samples=2 * 8 * 4)
    first = distil(config, tmp_path)
    assert first["epoch"] == 4 and first["beta"] == 0.0 and first["student_share"] == 1.0
    rows = list(csv.DictReader((tmp_path / "progress.csv").open()))
    assert [r["epoch"] for r in rows] == ["1", "2", "3", "4"]
    assert float(rows[0]["beta"]) == 1.0 and float(rows[0]["student_share"]) == 0.0
    assert float(rows[-1]["loss"]) < 0.5 * float(rows[0]["loss"])
    student, meta = load_student(tmp_path / "student.pt")
    assert meta["samples"] == 64 and json.loads(meta["train_config"])["hidden"] == [64, 64]
    with torch.no_grad():
        assert student(torch.zeros(3, OBS_SIZE)).shape == (3, 69)
    more = distil(StudentConfig(**{**config.__dict__, "total_samples": 2 * 8 * 6}), tmp_path)
    assert more["epoch"] == 6 and more["samples"] == 96


def test_a_damaged_student_file_is_reported_by_name(tmp_path):
    bad = tmp_path / "student.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(Exception, match="physics student .*student.pt"):
        load_student(bad)


def test_a_student_file_drives_the_physics_follower_from_the_plan(tmp_path):
    from trace_pace_addon.pace.follow import PhysicsSim, load_controller
    from trace_pace_addon.pace.student import Student, StudentControl, _save
    torch.manual_seed(0)
    student = Student(hidden=(32, 32))
    config = StudentConfig(hidden=[32, 32])
    _save(student, torch.optim.Adam(student.parameters()), {"epoch": 0, "samples": 0, "seconds": 0.0}, config,
          {"assist": 0.5, "assist_cap_scales": True}, tmp_path)
    controller, meta = load_controller(tmp_path / "student.pt")
    assert isinstance(controller, StudentControl) and meta["assist"] == 0.5
    shapes = [BodyShape(), BodyShape(height=1.6)]
    sim = PhysicsSim(shapes, policy_path=tmp_path / "student.pt")
    assert sim.assist == 0.5 and sim.cap_scales
    t = np.arange(61) * 0.1  # 6 s walking +x at 1 m/s, the second agent 3 m to the side
    plans = np.stack([np.stack([t, np.full_like(t, y)], -1) for y in (0.0, 3.0)])
    sim.set_reference(sim.reference_for(plans, np.zeros((2, 61)), 0.1), plans, 0.1)
    points, _ = trajectory_observation(sim.tracker)
    np.testing.assert_allclose(np.linalg.norm(points, axis=-1), np.tile(0.5 * np.arange(1, 11), (2, 1)), atol=0.15)
    tr = sim.tracker
    expected = tr.reference_targets() + 0.3 * np.clip(StudentControl(load_student(tmp_path / "student.pt")[0])(tr), -4, 4)
    sim.run(1)
    np.testing.assert_allclose(sim.world.data.ctrl[sim.world.actuators], expected, atol=1e-5)


def test_the_buffer_keeps_the_most_recent_labelled_states():
    from trace_pace_addon.pace.student import _Buffer
    buffer = _Buffer(5)
    for start in (0, 3, 6):  # 3 states at a time: 9 added, the last 5 kept
        ids = torch.arange(start, start + 3, dtype=torch.float32)
        buffer.add(ids[:, None].expand(3, OBS_SIZE), ids[:, None].expand(3, 69))
    assert buffer.filled == 5
    assert sorted(buffer.obs[:, 0].tolist()) == [4.0, 5.0, 6.0, 7.0, 8.0]
    obs, labels = buffer.sample(50)
    assert set(obs[:, 0].tolist()) <= {4.0, 5.0, 6.0, 7.0, 8.0} and torch.equal(obs[:, 0], labels[:, 0])


def test_a_tiny_distillation_on_a_crowd_worker_and_a_lone_one_learns_the_crowd_map(tmp_path):
    config = StudentConfig(workers=2, envs_per_worker=2, clips_per_body=1, terrain_tiles=0, crowd=2, crowd_workers=1,
                           crowd_map=True, steps_per_epoch=8, teacher_epochs=1, buffer=1000, updates_per_epoch=5,
                           batch=64, hidden=[32], total_samples=4 * 8 * 2)
    row = distil(config, tmp_path)
    assert row["epoch"] == 2 and np.isfinite(row["loss"])
    student, _ = load_student(tmp_path / "student.pt")
    assert student.crowd_map and student.obs_size == CROWD_OBS_SIZE
