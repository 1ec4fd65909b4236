"""CrowdState: where a run starts from the scene, and what advancing it by an executed segment records."""
import numpy as np
import pytest

from trace_pace_addon.crowd_state import AgentEvent, CrowdState, Segment
from trace_pace_addon.scene import CrowdScene


def scene():
    return CrowdScene.from_dict({"version": 1, "duration": 4.0, "agents": [
        {"id": "a", "position": [0, 0], "heading": 0.3, "speed": 1.4,
         "waypoints": [{"position": [1, 0]}, {"position": [1.2, 0]}, {"position": [5, 0]}]},
        {"id": "b", "position": [2, 3], "heading": -1.5, "past": [[2, 3.8], [2, 3.4], [2, 3.0]]}]})


def test_starts_at_the_scene_with_the_current_speed_from_the_past_or_the_preferred_speed():
    state = CrowdState.start(scene())
    assert state.steps == 0 and state.time == 0.0
    np.testing.assert_array_equal(state.positions[:, 0], [[0, 0], [2, 3]])
    np.testing.assert_allclose(state.headings[:, 0], [0.3, -1.5])
    np.testing.assert_allclose(state.speeds, [1.4, 4.0])  # b's past steps 0.4 m per 0.1 s
    np.testing.assert_array_equal(state.step_velocities(), np.zeros((2, 2)))
    assert state.next_waypoints() == [0, 0]


def test_advance_appends_the_segment_marks_waypoints_in_order_and_keeps_events():
    state = CrowdState.start(scene())
    x = 0.1 * np.arange(1, 11)  # a walks 1 m along x in 1 s; b stands
    positions = np.stack([np.stack([x, 0 * x], -1), np.tile([2.0, 3.0], (10, 1))])
    fall = AgentEvent(agent=1, kind="fall", time=0.5, position=(2.0, 3.0))
    state.advance(Segment(positions=positions, headings=np.zeros((2, 10)), speeds=np.ones((2, 10)),
                          events=[fall], follower_state="sim"))
    assert state.steps == 10 and state.time == pytest.approx(1.0)
    np.testing.assert_allclose(state.step_velocities()[0], [1.0, 0.0])
    # (1, 0) within 0.5 m from x = 0.5 (t = 0.5 s), then (1.2, 0) from x = 0.7; (5, 0) not yet
    assert state.reached[0] == [pytest.approx(0.5), pytest.approx(0.7)] and state.next_waypoints() == [2, 0]
    assert state.events == [fall] and state.follower_state == "sim"
    with pytest.raises(ValueError, match="segment"):
        state.advance(Segment(positions=positions[:1], headings=np.zeros((1, 10)), speeds=np.ones((1, 10))))
