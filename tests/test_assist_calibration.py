"""The bundle's run-time assist calibration judges the policy on terrain as well as on flat ground."""
import numpy as np
import torch

from trace_pace_addon.pace import train


class FakeEnv:
    """Falls on every step below `flat_needs` on flat ground, below `terrain_needs` on terrain."""
    flat_needs, terrain_needs = 0.3, 0.6
    made = []

    def __init__(self, config):
        self.config, self.assist = config, 1.0
        FakeEnv.made.append(config)

    def reset(self):
        return np.zeros((self.config.num_envs, 3), np.float32)

    def step(self, action):
        need = self.terrain_needs if self.config.terrain_tiles else self.flat_needs
        term = np.full(self.config.num_envs, self.assist < need - 1e-9)
        return self.reset(), np.zeros(len(term)), term, np.zeros(len(term), bool), {"assist_force": np.full(len(term), 100.0 * self.assist)}


class StillPolicy:
    def act(self, obs, deterministic=True):
        return torch.zeros(obs.shape[0], 2)


def test_calibration_picks_the_level_the_terrain_needs(monkeypatch):
    FakeEnv.made = []
    monkeypatch.setattr(train, "TrackingEnv", FakeEnv)
    result = train.calibrate_assist(StillPolicy(), 0.2, envs=4, steps=10)
    assert {c.terrain_tiles for c in FakeEnv.made} == {0, train.CALIBRATION_TERRAIN_TILES}
    assert result["level"] == 0.6  # flat ground alone would have passed at 0.3
    row = result["tried"][0.3]
    assert row["falls_per_10s_flat"] == 0.0 and row["falls_per_10s_terrain"] > train.CALIBRATION_FALLS
    assert row["falls_per_10s"] == row["falls_per_10s_terrain"]
    assert row["stopped"] == round(1 / 30, 2)  # every body fell on the first step: no need to go on
    assert "falls_per_10s_terrain" not in result["tried"][0.2]  # failed on flat ground: terrain not tried
    assert list(result["tried"]) == [0.2, 0.25, 0.3, 0.4, 0.5, 0.6]
    assert "stopped" not in result["tried"][0.6]


def test_calibration_falls_back_to_full_assist(monkeypatch):
    monkeypatch.setattr(FakeEnv, "terrain_needs", 2.0)
    monkeypatch.setattr(train, "TrackingEnv", FakeEnv)
    assert train.calibrate_assist(StillPolicy(), 0.5, envs=2, steps=5)["level"] == 1.0


def test_every_level_starts_from_the_same_clips_and_frames():
    from trace_pace_addon.pace.env import EnvConfig, TrackingEnv
    from trace_pace_addon.pace.follow import load_tracker
    policy = load_tracker(None)[0]
    env = TrackingEnv(EnvConfig(num_envs=2, clips_per_body=3, seed=0))
    runs = []
    for _ in range(2):
        force = []
        train._rollout_falls(policy, env, 0.5, 5, allowed=1e9, force=force, seed=3)
        runs.append(force)
    # the same start and a deterministic policy: the same rollout (up to the solver's warm start, 1e-13)
    np.testing.assert_allclose(runs[0], runs[1], rtol=1e-9)
    force = []
    train._rollout_falls(policy, env, 0.5, 5, allowed=1e9, force=force, seed=4)
    assert not np.allclose(force, runs[0], rtol=1e-3)
