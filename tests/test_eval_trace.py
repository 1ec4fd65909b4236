"""Evaluation plumbing on a small generated ORCA-Maps cache: planning problems per scene, the scores
of ground truth (no error, no realism gap), and the baselines' arithmetic."""
import json
from dataclasses import FrozenInstanceError, replace

import numpy as np
import pytest
import torch

from trace_pace_addon.data import orca_gen, samples
from trace_pace_addon.evaluation import cli, report
from trace_pace_addon.evaluation import trace as T1
from trace_pace_addon.evaluation import trace_problems as E
from trace_pace_addon.evaluation import trace_real as T2
from trace_pace_addon.trace import guidance as G


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    d = tmp_path_factory.mktemp("orca_eval")
    orca_gen.generate("maps", 10, seed=4, out_dir=d / "scenes")
    paths = samples.extract_orca(d / "scenes", d / "samples_tiny")
    return E.with_obstacles(E.load_eval_scenes(paths[0], None), d / "scenes" / "scenes_train.npz")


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
    # ORCA keeps its 0.4 m disks off obstacles and off each other: the paper's scoring gives 0 ...
    assert m["obstacle_disk"] == 0 and m["agent_disk"] == 0
    # ... while the corners of the old 0.8 m footprint box overlap obstacles
    assert 0 < m["obstacle"] < 0.2


def test_disk_scores_count_a_pushed_agent(scenes):
    """Moving one ground-truth agent onto its nearest obstacle (and another onto a neighbour) is caught."""
    from shapely.geometry import Point, Polygon
    from shapely.ops import nearest_points, unary_union
    sc = next(s for s in scenes if s.obstacles and len(s.gt) > 1)
    p = sc.gt[:, :E.EVAL_STEPS + 1].copy()
    h = sc.gt_headings[:, :E.EVAL_STEPS + 1]
    blocked = unary_union([Polygon(o) for o in sc.obstacles])
    edge = np.array(nearest_points(blocked, Point(p[0, 10]))[0].coords[0])
    p[0, 10] = edge + (p[0, 10] - edge) / np.linalg.norm(p[0, 10] - edge) * 0.38  # 2 cm into the obstacle
    p[1, 20] = p[0, 20] + [0.78, 0.0]  # discs of 0.4 m overlapping by 2 cm
    m = E.score([sc], [p], [h], set())
    assert m["obstacle_disk"] == pytest.approx(1 / (len(p) * E.EVAL_STEPS))
    assert m["agent_disk"] == pytest.approx(2 / len(p))


def test_min_ade_picks_the_best_sample_and_cv_baseline(scenes):
    good = [np.concatenate([sc.gt[:, None], sc.gt[:, None] + 5.0], 1) for sc in scenes]
    for steps in (T2.STANDARD_STEPS, T2.FULL_STEPS):
        ade, fde = T2.min_ade_fde(good, scenes, steps)
        assert ade == pytest.approx(0, abs=1e-6) and fde == pytest.approx(0, abs=1e-6)
    cv_ade, cv_fde = T2.min_ade_fde(T2.constant_velocity(scenes), scenes)
    best_ade, best_fde = T2.min_ade_fde(T2.constant_velocity(scenes, samples=20), scenes)
    assert 0 < cv_ade < cv_fde and best_ade <= cv_ade + 1e-9 and best_fde <= cv_fde + 1e-9


def test_standard_protocol_scores_the_2_5_hz_points_up_to_4_8_s(scenes):
    sc = scenes[0]
    off = sc.gt[:, None].copy()
    off[:, :, 49:, 0] += 10.0  # wrong only after 4.8 s: invisible to the standard protocol
    assert T2.min_ade_fde([off], [sc], T2.STANDARD_STEPS) == pytest.approx((0, 0), abs=1e-6)
    ade, fde = T2.min_ade_fde([off], [sc], T2.FULL_STEPS)
    assert fde == pytest.approx(10.0) and ade == pytest.approx(10.0 * 4 / 52)
    assert list(T2.STANDARD_STEPS) == [4 * k for k in range(1, 13)]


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
    pred = T2.constant_velocity([straight], samples=5)
    assert pred[0].shape == (n, 5, 53, 2)
    assert T2.min_ade_fde(pred, [straight]) == pytest.approx((0, 0), abs=1e-4)  # sample 0 is unperturbed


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
    assert T2.held_out(orca, "zara1") and T2.held_out(eth, "eth") and not T2.held_out(eth, "hotel")
    options = T2.Table2Options(cache_dir=tmp_path, weights=orca, mixed_weights=eth)
    assert [m for m, _ in T2.real_models(options, "eth")] == ["ORCA-only", "mixed"]
    assert [m for m, _ in T2.real_models(options, "univ")] == ["ORCA-only"]
    assert [m for m, _ in T2.real_models(replace(options, models=("mixed",)), "eth")] == ["mixed"]
    missing = replace(options, split_weights=str(tmp_path / "missing" / "{split}" / "trace.pt"))
    with pytest.raises(FileNotFoundError, match="missing/zara2/trace.pt"):
        T2.real_models(missing, "zara2")


def test_guidance_weight_overrides_are_checked():
    w = E.guidance_weights("obstacle_avoidance=30, agent_avoidance=2000")
    assert w["obstacle_avoidance"] == 30 and w["agent_avoidance"] == 2000 and w["waypoint"] == 30000
    assert E.guidance_weights(None) == G.DEFAULT_WEIGHTS  # the 100-step sampler: the released weights
    fast = E.guidance_weights(None, steps=10)
    assert fast["obstacle_avoidance"] == 10 * G.DEFAULT_WEIGHTS["obstacle_avoidance"]
    assert {k: v for k, v in fast.items() if k != "obstacle_avoidance"} == \
        {k: v for k, v in G.DEFAULT_WEIGHTS.items() if k != "obstacle_avoidance"}
    with pytest.raises(ValueError, match="obstacles"):
        E.guidance_weights("obstacles=3")
    # weights given for 100 steps (the Blender panel's) scale the same way
    assert G.weights_for_steps(5, {"obstacle_avoidance": 4.0, "waypoint": 1.0}) == {"obstacle_avoidance": 80.0, "waypoint": 1.0}


def test_command_line_flags_become_typed_options(tmp_path):
    args = cli.trace_parser().parse_args(["--table", "orca", "--rows", "none, all", "--no-orca", "--steps", "100",
                                          "--cache", str(tmp_path / "c.npz")])
    options = cli.trace_options(args)
    assert isinstance(options, T1.Table1Options) and options.rows == ("none", "all") and not options.orca
    assert options.steps == 100 and options.cache == tmp_path / "c.npz" and options.selection == "scene"
    assert [j[2] for j in T1._jobs(options.rows)] == ["none"] + ["all three"] * 3
    only = cli.trace_options(cli.trace_parser().parse_args(["--table", "orca", "--rows", "none,all", "--methods", "TRACE"]))
    assert [(j[0], j[2]) for j in T1._jobs(only.rows, only.methods)] == [("TRACE", "none"), ("TRACE", "all three")]
    with pytest.raises(ValueError, match="TRACE-Filtre"):
        T1._jobs(None, ("TRACE-Filtre",))
    with pytest.raises(FrozenInstanceError):
        options.steps = 10
    real = cli.trace_options(cli.trace_parser().parse_args(["--table", "real", "--cfg-weights=-0.5",
                                                            "--guidance-splits", "", "--split-weights", ""]))
    assert real.cfg_weights == (-0.5,) and real.guidance_splits == () and real.split_weights is None
    assert real.test_cache("zara1") == cli.CACHE / "samples_eth_ucy_zara1_test.npz"


def test_paper_numbers_sit_beside_ours():
    assert report.beside(0.0123, report.PAPER_TABLE1[("obstacle", "TRACE")][1]) == "0.012 (0.014)"
    assert report.beside(float("nan"), None) == "-"
    assert report.PAPER_TABLE1[("-", "ground truth")][1:3] == (0.0, 0.0)


def test_table1_prints_disk_and_box_scores_beside_the_paper(tmp_path_factory):
    d = tmp_path_factory.mktemp("orca_table1")
    orca_gen.generate("maps", 10, seed=4, out_dir=d / "scenes")
    cache = samples.extract_orca(d / "scenes", d / "samples_tiny")[0]
    options = T1.Table1Options(cache=cache, orca_scenes=d / "scenes" / "scenes_train.npz", scenes=2, samples=2,
                               steps=2, rows=("waypoint",), orca=False)
    text = T1.table_orca(options, E.Progress())
    assert "| obstacle coll (disk) | obstacle coll (box, old) | agent coll (disk) | agent coll (old) |" in text
    rows = {tuple(c.strip() for c in line.strip("|").split("|")[:2]): line for line in text.split("\n")
            if line.startswith("| TRACE") or line.startswith("| ground")}
    assert set(rows) == {("TRACE", "waypoint"), ("TRACE-Filter", "waypoint"), ("TRACE-Noisy", "waypoint"),
                         ("ground truth", "-")}
    assert "(0.105) |" in rows[("TRACE", "waypoint")]  # the paper's waypoint error beside ours
    assert "| 0.000 | 0.000 (0.000) |" in rows[("ground truth", "-")]  # guide err, then the disk obstacle score
