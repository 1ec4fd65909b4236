"""Plans -> physics with the bundled tracker: standing, walking, falls reported, result, bake keys and USD."""
import numpy as np
import pytest
import torch
from pxr import Usd, UsdSkel

from trace_pace_addon import pipeline
from trace_pace_addon.motion.body import BodyShape
from trace_pace_addon.pace.env import Tracker
from trace_pace_addon.pace.follow import DEFAULT_POLICY, follow_plans, physics_summary
from trace_pace_addon.pace.policy import ActorCritic
from trace_pace_addon.pace.train import export_policy, load_policy
from trace_pace_addon.progress import Progress
from trace_pace_addon.result import CrowdResult
from trace_pace_addon.scene import CrowdScene


def test_bundled_policy_loads_without_pickle_and_matches_the_tracker():
    policy, meta = load_policy(DEFAULT_POLICY)
    assert policy.obs_size == Tracker.OBS_SIZE and policy.act_size == Tracker.ACT_SIZE
    assert 0.0 <= meta["assist"] <= meta["run_assist"] <= 1.0 and meta["samples"] > 0


def test_standing_humanoid_does_not_fall_for_two_seconds():
    still = np.zeros((1, 21, 2))
    out = follow_plans(still, np.zeros((1, 21)), 0.1, [BodyShape()])
    assert not out["fell"][0] and not out["lost"][0]
    pelvis = out["root_positions"][0]
    assert pelvis[:, 2].min() > 0.75  # upright all the time
    assert np.linalg.norm(pelvis[-1, :2] - pelvis[0, :2]) < 0.3


def _walk(n=2, steps=31, speed=1.2):
    t = np.arange(steps) * 0.1
    pos = np.stack([np.stack([speed * t, np.full(steps, 2.0 * i)], -1) for i in range(n)])
    return pos, np.zeros((n, steps))


def test_a_collapsing_controller_is_reported_as_a_fall(tmp_path):
    # A policy whose residuals bend every joint by 1.2 rad and no assist: the body must go down.
    policy = ActorCritic(Tracker.OBS_SIZE, Tracker.ACT_SIZE)
    with torch.no_grad():
        policy.actor[-1].bias.fill_(4.0)
    path = tmp_path / "collapse.pt"
    export_policy(policy, path, {"assist": 0.0, "samples": 1})
    pos, head = _walk(n=1)
    out = follow_plans(pos, head, 0.1, [BodyShape()], policy_path=path)
    assert out["fell"][0]
    falls = [e for e in out["events"] if e["kind"] == "fell"]
    assert len(falls) == 1 and falls[0]["agent"] == 0 and 0.0 < falls[0]["time"] < 3.0
    assert np.linalg.norm(np.array(falls[0]["position"][:2]) - pos[0, 0]) < 2.0
    assert out["root_positions"][0, -1, 2] < 0.5  # and it is still there, lying, at the end


def _scene(duration, fps=24):
    return CrowdScene.from_dict({
        "version": 1, "duration": duration, "fps": fps, "seed": 3,
        "agents": [{"id": "a", "position": [0, 0], "heading": 0.0, "waypoints": [{"position": [3, 0]}]},
                   {"id": "b", "position": [0, 3], "heading": 0.0, "waypoints": [{"position": [3, 3]}],
                    "body": {"height": 1.6, "gender": "female"}}],
        "obstacles": [{"polygon": [[1.2, 5], [2, 5], [2, 6], [1.2, 6]], "height": 1.0}],
    })


def test_open_loop_physics_round_trips_through_result_and_usd(tmp_path):
    scene = _scene(2.0)
    result = pipeline.animate(scene, pipeline.plan(scene, "orca"), "physics")
    frames = result.motion["root_positions"].shape[1]
    assert frames == 2 * 24 + 1 and result.motion["fps"] == 24
    for key in ("physics_fell", "physics_lost", "physics_assist_force_mean", "physics_assist_force_max"):
        assert result.extras[key].shape == (2,)
    # The pelvis follows the plan: within 0.3 m of the planned root path at every plan step.
    plan_t = np.arange(result.plan_positions.shape[1]) * result.plan_dt
    pelvis = result.motion["root_positions"][:, np.round(plan_t * 24).astype(int), :2]
    assert np.abs(pelvis - result.plan_positions).max() < 0.3
    path = result.save(tmp_path / "r.npz")
    back = CrowdResult.load(path)
    np.testing.assert_array_equal(back.motion["joint_quaternions"], result.motion["joint_quaternions"])
    np.testing.assert_array_equal(back.extras["physics_event_kind"], result.extras["physics_event_kind"])
    assert physics_summary(back.extras, back.agent_ids)[0].startswith("physics: ")

    usd = pipeline.write_usd(back, tmp_path / "crowd.usdc")
    stage = Usd.Stage.Open(str(usd))
    assert stage.GetEndTimeCode() - stage.GetStartTimeCode() == frames - 1
    anim = UsdSkel.Animation(next(p for p in stage.Traverse() if p.IsA(UsdSkel.Animation)))
    rotations = np.array(anim.GetRotationsAttr().Get(stage.GetStartTimeCode() + 10))
    assert rotations.shape == (24, 4) and np.isfinite(rotations).all()


def test_closed_loop_trace_replans_from_the_simulated_bodies():
    scene = _scene(6.0, fps=30)
    messages = []
    progress = Progress(lambda f, m: messages.append((f, m)))
    result = pipeline.animate(scene, planner="trace", motion="physics", progress=progress)
    motion = result.motion
    assert motion["root_positions"].shape[1] == 6 * 30 + 1
    # The executed paths are the simulated pelvis, at 10 Hz (TRACE's next history came from the simulation).
    np.testing.assert_allclose(result.plan_positions[:, 1:], motion["root_positions"][:, 3::3, :2], atol=1e-5)
    # Both walk to their goals 3 m ahead, across two plans (at 0 s, and at 2 s, which reaches the end).
    ends = np.linalg.norm(result.plan_positions[:, -1] - [[3, 0], [3, 3]], axis=1)
    assert ends.max() < 1.0
    replans = {m for _, m in messages if m.startswith("trace:")}
    assert replans == {"trace: 2.0 / 6.0 s executed", "trace: 6.0 / 6.0 s executed"}
    fractions = [f for f, _ in messages]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0


def test_physics_gives_the_same_motion_on_any_thread_count():
    """The policy's matrix products differ by ~1e-7 between 1 and 2 torch threads, and a closed loop of
    bodies and replans grows that into different falls (the demo: 21 against 8 failed bodies of 100)."""
    pos, head = _walk(n=6, steps=21)
    threads, runs = torch.get_num_threads(), []
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            runs.append(follow_plans(pos, head, 0.1, [BodyShape()] * 6)["root_positions"])
    finally:
        torch.set_num_threads(threads)
    assert torch.get_num_threads() == threads
    np.testing.assert_array_equal(runs[0], runs[1])
