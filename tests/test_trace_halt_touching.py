"""With physics, TRACE also halts pairs that start a plan touching (`_halt`'s `touching`), so a pair the last
plan stopped at the halt's tolerance cannot walk into the other on the next plan; kinematic scenes do not."""
import numpy as np
import pytest

from trace_pace_addon import pipeline
from trace_pace_addon.trace import planner as P
from test_value_guidance_default import small_scene


def head_on(gap: float):
    """Two agents `gap` apart walking into each other at 1 m/s, one sample each (20 steps at 10 Hz)."""
    steps = np.arange(1, 21)[:, None] * 0.1
    east = np.concatenate([steps, np.zeros((20, 1))], 1)
    west = np.concatenate([gap - steps, np.zeros((20, 1))], 1)
    positions = np.stack([east[None], west[None]])  # (2 agents, 1 sample, 20, 2)
    speeds = np.full((2, 1, 20), 1.0)
    headings = np.stack([np.zeros((1, 20)), np.full((1, 20), np.pi)])
    return positions, speeds, headings, np.array([[0.0, 0.0], [gap, 0.0]])


def closest(positions):
    return np.linalg.norm(positions[0, 0] - positions[1, 0], axis=-1).min()


@pytest.mark.parametrize("touching", [False, True])
def test_a_pair_starting_touching_is_halted_only_with_touching(touching):
    need = 0.6  # two discs of 0.3 m
    positions, speeds, headings, start = head_on(need - P.HALT_OVERLAP / 2)  # touching, within the tolerance
    P.separate(positions, np.zeros((2, 1)), np.array([0, 0]), np.array([0.3, 0.3]), start=start, speeds=speeds,
               headings=headings, halt_touching=touching)
    if touching:
        assert closest(positions) >= need - P.HALT_OVERLAP - 1e-9
        assert (speeds[:, 0, -1] == 0).all()  # both stand from their stop
    else:
        assert closest(positions) < 0.1  # left to walk through each other, as before


def test_a_pair_starting_deeper_than_the_tolerance_is_left_to_easing_either_way():
    positions, speeds, headings, start = head_on(0.6 - 2 * P.HALT_OVERLAP)
    P.separate(positions, np.zeros((2, 1)), np.array([0, 0]), np.array([0.3, 0.3]), start=start, speeds=speeds,
               headings=headings, halt_touching=True)
    assert (speeds > 0).all()  # halting them would hold them face to face for good


def test_the_closed_loop_with_physics_plans_with_touching_and_the_plain_plan_without(monkeypatch):
    import trace_pace_addon.pace.follow as follow
    from test_speed_cap import RecordingFollower
    monkeypatch.setattr(follow, "PhysicsFollower", RecordingFollower)
    made = []
    original = pipeline.make_planner

    def recording(name, options=None, **kw):
        made.append(dict(options or {}))
        return original(name, options, **kw)
    monkeypatch.setattr(pipeline, "make_planner", recording)
    pipeline.run_pipeline(small_scene(), "trace", "physics", planner_options={"value_guidance": False})
    pipeline.run_pipeline(small_scene(), "trace", "physics", planner_options={"value_guidance": False,
                                                                              "halt_touching": False})
    pipeline.run_pipeline(small_scene(), "trace", "kinematic")
    assert [m.get("halt_touching") for m in made] == [True, False, None]
    assert P.TracePlanner(options={"halt_touching": True}).halt_touching
