"""eval pacer / system: the settings and the measures, on tiny runs."""
import numpy as np
import torch

from trace_pace_addon.evaluation import pacer


def test_eval_pacer_reports_grazes_and_the_judges_reward():
    torch.set_num_threads(1)
    options = pacer.PacerEvalOptions(agents=3, seconds=1.0, scenes=1, settings=("crowd",), plans=("procedural",))
    rows = pacer.run(options, progress=lambda _: None)
    assert [(r["plans"], r["motion"]) for r in rows] == [("procedural", "physics")]
    row = rows[0]
    assert 0.0 <= row["touched"] <= row["grazed"] <= 1.0 and np.isfinite(row["discrim"])
    text = pacer.table(rows, options, "eval pacer")
    assert row["touched_obstacle"] == 0.0 and row["touched_agent"] == row["touched"]  # the crowd has no obstacles
    assert f"{row['touched']:.3f} ({row['touched_obstacle']:.3f} / {row['touched_agent']:.3f})" in text
    assert "| grazed |" in text and f"{row['discrim']:.3f} (2.320)" in text


def test_contacts_are_split_into_obstacle_and_agent_contacts():
    extras = {"physics_fell": np.zeros(4, bool),
              "physics_event_agent": np.array([0, 1, 1, 2, 2], np.int32),
              "physics_event_kind": np.array([2, 3, 3, 2, 3], np.int8)}  # obstacle, agent x2, obstacle + agent
    hit = pacer.contacts_by_kind(extras)
    assert hit["hit_obstacle"].tolist() == [True, False, True, False]
    assert hit["hit_agent"].tolist() == [False, True, True, False]


def test_eval_settings_take_the_planners_clearance():
    setting = pacer.make_setting("crowd", 5, 2.0, np.random.default_rng(0), radius=0.45)
    assert np.allclose(setting.scene.radii(), 0.45)
    with np.testing.assert_raises(ValueError):
        pacer.PacerEvalOptions(radius=0.8).check()


def test_the_style_column_judges_each_body_only_before_it_fell():
    class Judge:  # records what the style judge is asked to score
        def reward(self, motion, frames=None):
            self.frames = list(frames)
            return 1.0

    extras = {"physics_fell": np.array([True, False, True]),
              "physics_event_agent": np.array([0, 1, 2, 2], np.int32),
              "physics_event_kind": np.array([0, 3, 0, 0], np.int8),  # fell, hit_agent, fell, fell again
              "physics_event_time": np.array([0.5, 0.2, 1.5, 1.0], np.float32)}
    motion = {"joint_quaternions": np.zeros((3, 60, 24, 4), np.float32), "fps": 30}
    judge = Judge()
    out = pacer.upright_style(extras, motion, judge)
    assert judge.frames == [15, 60, 30]  # the first fall counts; a contact does not shorten the motion
    assert out["upright"] == (15 + 60 + 30) / 180


def test_the_judge_scores_the_kept_frames_as_their_own_motion():
    from trace_pace_addon.pace import style
    from trace_pace_addon.pace.style import StyleScore
    from trace_pace_addon.motion.database import load_database
    rng = np.random.default_rng(0)
    q = np.stack([load_database().quats[:40], load_database().quats[:40]]).astype(np.float64)
    noise = rng.normal(size=(20, 24, 4))
    q[1, 20:] = noise / np.linalg.norm(noise, axis=-1, keepdims=True)  # agent 1 "falls" into noise at frame 20
    judge = StyleScore()
    assert judge.reward({"joint_quaternions": q}, [40, 40]) == judge.reward({"joint_quaternions": q})
    cut = judge.reward({"joint_quaternions": q}, [40, 20])
    expected = style.score(judge.disc, style.motion_windows([q[0], q[1, :20]], stride=2))["reward"]
    assert cut == expected > judge.reward({"joint_quaternions": q})  # the noise scored no longer


def test_eval_follows_the_plans_retimed_to_the_speed_cap(monkeypatch):
    import pytest
    from trace_pace_addon.evaluation import cli
    from trace_pace_addon.speed_cap import step_speeds

    class Stop(Exception):
        pass

    t = np.arange(21) * 0.1
    fast = np.stack([3.0 * t, 0 * t], -1)[None]  # one agent asked to run 3 m/s
    seen = []

    def follow(pos, head, dt, *args, **kwargs):
        seen.append(step_speeds(pos[:, 1:], pos[:, 0], dt).max())
        raise Stop

    monkeypatch.setattr(pacer, "plans_for", lambda *args: (fast, np.zeros((1, 21))))
    monkeypatch.setattr(pacer, "follow_plans", follow)
    for cap, top in ((1.5, 1.5), (0.0, 3.0), (None, 2.0)):  # None: the bundled tracker's training speed
        options = pacer.PacerEvalOptions(agents=3, seconds=2.0, scenes=1, settings=("crowd",), plans=("orca",),
                                         speed_cap=cap)
        with pytest.raises(Stop):
            pacer.run(options, progress=lambda _: None)
        assert seen[-1] == pytest.approx(top, abs=1e-6)
    with pytest.raises(ValueError, match="speed_cap: 30 m/s"):
        pacer.PacerEvalOptions(speed_cap=30).check()
    # the command line's --speed-cap reaches the options
    got = {}
    monkeypatch.setattr(pacer, "run", lambda options: got.setdefault("cap", options.speed_cap) and [])
    monkeypatch.setattr(pacer, "table", lambda *args: "")
    cli.eval_physics(["--speed-cap", "1.7", "--settings", "crowd", "--plans", "orca"])
    assert got["cap"] == 1.7


def test_the_system_rows_guide_as_the_paper_and_the_product_do():
    from trace_pace_addon.evaluation import system
    setting = pacer.make_setting("obstacles", 4, 2.0, np.random.default_rng(0))
    guidance = {row: system._system_scene(setting, "obstacles", row, np.random.default_rng(1)).guidance
                for row in ("trace_none", "trace", "trace_all", "trace_all_value")}
    assert not any((guidance["trace_none"].waypoints, guidance["trace_none"].obstacle_avoidance))
    assert guidance["trace"].obstacle_avoidance and not guidance["trace"].agent_avoidance  # the paper's row
    assert guidance["trace_all"].obstacle_avoidance and guidance["trace_all"].agent_avoidance  # the product's
    assert guidance["trace_all_value"] == guidance["trace_all"]  # the product's, with the value on top
    assert {"trace_all", "trace_all_value"} <= set(system.SYSTEM_ROWS)
