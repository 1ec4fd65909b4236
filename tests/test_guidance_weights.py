"""Guidance weights mean one thing (issue 11): a weight is its value for the 100-step sampler wherever it is
given (the defaults, a scene file's guidance.weights, Blender's panel), and the planner scales it once."""
import pytest

from trace_pace_addon.scene import CrowdScene
from trace_pace_addon.trace import planner as P
from trace_pace_addon.trace.weights import DEFAULT_WEIGHTS, weights_for


class Sampled(Exception):
    pass


def _weights_used(monkeypatch, weights: dict, steps: int) -> dict:
    """The objectives' weights the TRACE planner passes to its sampler for a small scene."""
    def sample(model, schedule, ctx, objectives, *args, **kwargs):
        raise Sampled({o.name: o.weight for o in objectives})
    monkeypatch.setattr(P, "sample", sample)
    scene = CrowdScene.from_dict({
        "version": 1, "duration": 2.0, "seed": 0, "guidance": {"weights": weights},
        "agents": [{"id": "a", "position": [0, 0], "waypoints": [{"position": [3, 0]}]},
                   {"id": "b", "position": [0, 2], "waypoints": [{"position": [3, 2]}]}],
        "obstacles": [{"polygon": [[1.5, -0.5], [2.0, -0.5], [2.0, 0.5], [1.5, 0.5]], "height": 1.0}]})
    from trace_pace_addon.crowd_state import CrowdState
    with pytest.raises(Sampled) as caught:
        P.TracePlanner(options={"samples": 2, "steps": steps}).plan(CrowdState.start(scene))
    return caught.value.args[0]


def test_a_given_weight_equal_to_the_default_changes_nothing(monkeypatch):
    default = _weights_used(monkeypatch, {}, steps=10)
    given = _weights_used(monkeypatch, {"obstacle_avoidance": DEFAULT_WEIGHTS["obstacle_avoidance"]}, steps=10)
    assert given == default and default["obstacle_avoidance"] == DEFAULT_WEIGHTS["obstacle_avoidance"] * 10


def test_a_given_weight_is_scaled_for_the_steps_like_the_defaults(monkeypatch):
    assert _weights_used(monkeypatch, {"obstacle_avoidance": 4.0}, steps=10)["obstacle_avoidance"] == 40.0
    assert _weights_used(monkeypatch, {"obstacle_avoidance": 4.0}, steps=100)["obstacle_avoidance"] == 4.0
    assert _weights_used(monkeypatch, {"agent_avoidance": 7.0}, steps=10)["agent_avoidance"] == 7.0  # not scaled
    assert weights_for(5, {"waypoint": 1.0})["waypoint"] == 1.0 and weights_for(5)["obstacle_avoidance"] == 200.0
