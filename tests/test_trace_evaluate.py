"""Evaluation plumbing on a small generated ORCA-Maps cache: planning problems per scene, the scores
of ground truth (no error, no realism gap), and the baselines' arithmetic."""
import argparse
import json

import numpy as np
import pytest
import torch

from trace_pace_addon.data import orca_gen, samples
from trace_pace_addon.trace import evaluate as E


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    d = tmp_path_factory.mktemp("orca_eval")
    orca_gen.generate("maps", 10, seed=4, out_dir=d / "scenes")
    paths = samples.extract_orca(d / "scenes", d / "samples_tiny")
    return E.load_eval_scenes(paths[0], None)


def test_one_problem_per_scene_with_world_ground_truth(scenes):
    assert len(scenes) == 8  # the 8 training scenes of 10, one frame each
    for sc in scenes:
        n = len(sc.gt)
        assert sc.gt.shape == (n, 53, 2) and sc.ctx.ego_past.shape == (n, 31, 8) and sc.raster is not None
        np.testing.assert_allclose(sc.gt[:, 0], sc.ctx.world_from_agent[:, :2].numpy(), atol=1e-4)
        step = np.linalg.norm(np.diff(sc.gt, axis=1), axis=-1)
        assert step.max() < 0.25  # ORCA's 2 m/s limit at 10 Hz, in world coordinates


def test_ground_truth_scores_perfectly(scenes):
    pos = [sc.gt[:, :E.EVAL_STEPS + 1] for sc in scenes]
    head = [sc.gt_headings[:, :E.EVAL_STEPS + 1] for sc in scenes]
    m = E.score(scenes, pos, head, {"waypoint"})
    assert m["guide_err"] == pytest.approx(0, abs=1e-6)  # the trajectory passes its own 4 s position
    assert m["emd_speed"] == 0 and m["emd_lon"] == 0 and m["emd_lat"] == 0
    # ORCA keeps its 0.4 m disks off obstacles, but the corners of the 0.8 m footprint box can overlap
    assert m["obstacle"] < 0.2


def test_min_ade_picks_the_best_sample_and_cv_baseline(scenes):
    good = [np.concatenate([sc.gt[:, None], sc.gt[:, None] + 5.0], 1) for sc in scenes]
    for steps in (E.STANDARD_STEPS, E.FULL_STEPS):
        ade, fde = E.min_ade_fde(good, scenes, steps)
        assert ade == pytest.approx(0, abs=1e-6) and fde == pytest.approx(0, abs=1e-6)
    cv_ade, cv_fde = E.min_ade_fde(E.constant_velocity(scenes), scenes)
    best_ade, best_fde = E.min_ade_fde(E.constant_velocity(scenes, samples=20), scenes)
    assert 0 < cv_ade < cv_fde and best_ade <= cv_ade + 1e-9 and best_fde <= cv_fde + 1e-9


def test_standard_protocol_scores_the_2_5_hz_points_up_to_4_8_s(scenes):
    sc = scenes[0]
    off = sc.gt[:, None].copy()
    off[:, :, 49:, 0] += 10.0  # wrong only after 4.8 s: invisible to the standard protocol
    assert E.min_ade_fde([off], [sc], E.STANDARD_STEPS) == pytest.approx((0, 0), abs=1e-6)
    ade, fde = E.min_ade_fde([off], [sc], E.FULL_STEPS)
    assert fde == pytest.approx(10.0) and ade == pytest.approx(10.0 * 4 / 52)
    assert list(E.STANDARD_STEPS) == [4 * k for k in range(1, 13)]


def test_constant_velocity_is_exact_on_a_straight_walk(scenes):
    sc = scenes[0]
    n = len(sc.gt)
    v = np.array([1.2, 0.0])  # ego frame: straight ahead at 1.2 m/s
    ego = sc.ctx.ego_past.clone()
    ego[:, :, :2] = torch.from_numpy((np.arange(-30, 1)[:, None] * 0.1 * v).astype(np.float32))
    w = sc.ctx.world_from_agent.numpy().astype(np.float64)
    t = np.arange(53) * 0.1
    heading = np.stack([np.cos(w[:, 2]), np.sin(w[:, 2])], -1)
    gt = w[:, None, :2] + 1.2 * t[None, :, None] * heading[:, None]
    straight = E.EvalScene(E.Context(ego, sc.ctx.neigh_past, sc.ctx.raster, sc.ctx.speed0, sc.ctx.world_from_agent),
                           None, gt, np.repeat(w[:, 2:3], 53, 1), sc.extent, 0)
    pred = E.constant_velocity([straight], samples=5)
    assert pred[0].shape == (n, 5, 53, 2)
    assert E.min_ade_fde(pred, [straight]) == pytest.approx((0, 0), abs=1e-4)  # sample 0 is unperturbed


def test_forecast_batches_cover_every_sample_or_an_even_spread(tmp_path_factory, scenes):
    d = tmp_path_factory.mktemp("orca_fc")
    orca_gen.generate("interact", 4, seed=2, out_dir=d / "scenes")
    cache = samples.extract_orca(d / "scenes", d / "samples_fc")[0]
    total = len(np.load(cache)["t0"])
    every = E.load_forecast_batches(cache, None, chunk=7)
    assert sum(len(b.gt) for b in every) == total and max(len(b.gt) for b in every) <= 7
    few = E.load_forecast_batches(cache, 5, chunk=100)
    assert len(few) == 1 and len(few[0].gt) == 5
    np.testing.assert_allclose(few[0].gt[0], every[0].gt[0])  # the spread starts at the first sample


def test_a_model_is_tested_only_on_held_out_splits(tmp_path):
    def weights(name, caches):
        d = tmp_path / name
        d.mkdir()
        (d / "config.json").write_text(json.dumps({"train": {"caches": caches}}))
        return str(d / "trace.pt")
    orca = weights("orca", ["cache/samples_orca_maps_train.npz"])
    eth = weights("eth", ["cache/samples_orca_maps_train.npz", "cache/samples_eth_ucy_eth_train.npz"])
    assert E.held_out(orca, "zara1") and E.held_out(eth, "eth") and not E.held_out(eth, "hotel")
    args = argparse.Namespace(weights=orca, mixed_weights=eth, split_weights="")
    assert [m for m, _ in E.real_models(args, "eth")] == ["ORCA-only", "mixed"]
    assert [m for m, _ in E.real_models(args, "univ")] == ["ORCA-only"]
    args.models = "mixed"
    assert [m for m, _ in E.real_models(args, "eth")] == ["mixed"]
    args.split_weights, args.models = str(tmp_path / "missing" / "{split}" / "trace.pt"), None
    with pytest.raises(FileNotFoundError, match="missing/zara2/trace.pt"):
        E.real_models(args, "zara2")


def test_guidance_weight_overrides_are_checked():
    w = E.guidance_weights("obstacle_avoidance=30, agent_avoidance=2000")
    assert w["obstacle_avoidance"] == 30 and w["agent_avoidance"] == 2000 and w["waypoint"] == 30000
    assert E.guidance_weights(None) == E.G.DEFAULT_WEIGHTS  # the 100-step sampler: the released weights
    fast = E.guidance_weights(None, steps=10)
    assert fast["obstacle_avoidance"] == 10 * E.G.DEFAULT_WEIGHTS["obstacle_avoidance"]
    assert {k: v for k, v in fast.items() if k != "obstacle_avoidance"} == \
        {k: v for k, v in E.G.DEFAULT_WEIGHTS.items() if k != "obstacle_avoidance"}
    with pytest.raises(ValueError, match="obstacles"):
        E.guidance_weights("obstacles=3")
    # weights given for 100 steps (the Blender panel's) scale the same way
    assert E.G.weights_for_steps(5, {"obstacle_avoidance": 4.0, "waypoint": 1.0}) == {"obstacle_avoidance": 80.0, "waypoint": 1.0}
