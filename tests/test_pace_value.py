"""The task value for TRACE's value guidance: returns, features, differentiability."""
import numpy as np
import pytest
import torch

from trace_pace_addon.pace import value
from trace_pace_addon.pace.value import CUT, FAILED, GAMMA, TaskValue, ValueGuidance, discounted
from trace_pace_addon.terrain import Heightfield
from trace_pace_addon.trace.guidance import Plans


def test_discounted_returns_stop_at_failures_and_distrust_cut_episodes():
    steps = 400
    rewards = np.ones((steps, 2))
    ends = np.zeros((steps, 2), int)
    ends[9, 0] = FAILED  # env 0 fails at step 9: its first returns are exact and short
    ends[300, 1] = CUT  # env 1 hits a time limit at step 300
    ret, valid = discounted(rewards, ends)
    assert ret[9, 0] == pytest.approx((1 - GAMMA) * 1.0)
    assert ret[0, 0] == pytest.approx((1 - GAMMA) * sum(GAMMA ** k for k in range(10)))
    assert valid[:10, 0].all()
    assert valid[0, 1] and not valid[250, 1]  # 250 is within 2 / (1 - gamma) steps of the cut
    assert not valid[-1].any()  # the end of the data is not a horizon


def _plans(heading=0.0, speed=1.2, n=2, s=3):
    t = (torch.arange(52) + 1) * 0.1
    pos = torch.stack([speed * t * np.cos(heading), speed * t * np.sin(heading)], -1).expand(n, s, 52, 2).clone()
    pos = pos + torch.tensor([[3.0, 1.0], [0.0, 0.0]])[:, None, None, :]
    return Plans(positions=pos.requires_grad_(True), headings=torch.full((n, s, 52), heading),
                 speeds=torch.full((n, s, 52), speed), start=torch.tensor([[3.0, 1.0], [0.0, 0.0]]), dt=0.1)


def test_value_guidance_is_differentiable_in_the_plan_and_the_terrain(tmp_path):
    torch.manual_seed(0)
    value = TaskValue()
    path = tmp_path / "value.pt"
    torch.save({"model": value.state_dict(), "hidden": list(value.hidden), "info": "{}"}, path)
    slope = Heightfield((-10.0, -10.0), 0.5, np.tile(np.linspace(0.0, 4.0, 41), (41, 1)))
    guide = ValueGuidance(path, slope)
    plans = _plans()
    v = guide(plans)
    assert v.shape == (2, 3) and ((v > 0) & (v < 1)).all()
    v.sum().backward()
    grad = plans.positions.grad
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    # Only the ten points 0.5 s apart are read, so the other frames get no gradient.
    read = torch.zeros(52, dtype=bool)
    read[torch.arange(1, 11) * 5 - 1] = True
    assert grad[..., ~read, :].abs().max() == 0
    # The plan is seen from the body: the same plan turned and moved elsewhere on flat ground has the same value.
    flat = ValueGuidance(path, None)
    a = flat(_plans(heading=0.0))
    b = flat(_plans(heading=1.0))
    torch.testing.assert_close(a, b, atol=1e-5, rtol=0)


def test_value_training_refuses_too_short_a_collection(tmp_path):
    with pytest.raises(SystemExit, match="--steps above"):
        value.main(["--out", str(tmp_path / "v.pt"), "--steps", "20", "--envs", "2", "--terrain-tiles", "0"])
    assert not (tmp_path / "v.pt").exists()
