"""TracePlanner in the replanning loop on CrowdScenes with a small untrained network saved like the bundled
weights: the missing-weights error, replanning past one horizon, seeding, histories and the objectives a
scene asks for."""

import numpy as np
import pytest
import torch

from trace_pace_addon import loop, maps
from trace_pace_addon.crowd_state import CrowdState
from trace_pace_addon.data.features import MODEL_NEIGHBOURS
from trace_pace_addon.plan_follower import PlanFollower
from trace_pace_addon.scene import CrowdScene
from trace_pace_addon.trace import planner as P
from trace_pace_addon.trace.config import ModelConfig, TraceConfig
from trace_pace_addon.trace.diffusion import Normaliser
from trace_pace_addon.trace.model import TraceModel

ORCA_ADD = [-3.54, 0.004, -1.36, 0.002, 0.015, 0.0006]
ORCA_DIV = [2.30, 0.46, 0.43, 0.19, 0.26, 0.18]


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    d = tmp_path_factory.mktemp("trace_weights")
    cfg = TraceConfig(model=ModelConfig(map_encoder="light", light_map_width=8, map_feature_dim=8, history_hidden=(32,),
                                        history_dim=16, cond_hidden=(32,), cond_dim=32, unet_base=8,
                                        unet_mults=(1, 2, 2), groups=4),
                      norm_add=ORCA_ADD, norm_div=ORCA_DIV)
    torch.manual_seed(0)
    model = TraceModel(cfg.model, Normaliser.from_lists(ORCA_ADD, ORCA_DIV))
    torch.save({k: v.half() if v.is_floating_point() else v for k, v in model.state_dict().items()}, d / "trace.pt")
    cfg.to_json(d / "config.json")
    return d / "trace.pt"


def scene(duration=8.0, **guidance):
    return CrowdScene.from_dict({
        "version": 1, "duration": duration, "seed": 5,
        "agents": [
            {"id": "a", "position": [0, 0], "heading": 0.0, "speed": 1.2,
             "waypoints": [{"position": [6, 1]}, {"position": [9, 4], "time": 7.5}]},
            {"id": "b", "position": [2, 3], "heading": -1.5, "speed": 1.0,
             "past": [[2, 4.0 - 0.1 * k] for k in range(11)][:-1] + [[2, 3]]},
            {"id": "c", "position": [-2, -2], "heading": 0.5},
        ],
        "groups": [["a", "c"]],
        "obstacles": [{"polygon": [[4, -3], [6, -3], [6, -1], [4, -1]]}],
        "guidance": guidance,
    })


def plan_trace(scene, weights=None, options=None):
    """Executed positions (N, T, 2), headings (N, T) and extras of TRACE plans replanned every 2 s."""
    result = loop.run(scene, P.TracePlanner(weights, options), PlanFollower())
    return result.plan_positions, result.plan_headings, result.extras


def test_missing_weights_names_the_file(tmp_path):
    missing = tmp_path / "nothing_here.pt"
    with pytest.raises(FileNotFoundError, match="nothing_here.pt"):
        plan_trace(scene(), weights=missing)


def test_plans_past_one_horizon_by_replanning_and_is_seeded(weights):
    opts = {"samples": 2, "steps": 3}
    pos, head, extras = plan_trace(scene(), weights=weights, options=opts)
    assert pos.shape == (3, 81, 2) and head.shape == (3, 81)
    np.testing.assert_allclose(pos[:, 0], [[0, 0], [2, 3], [-2, -2]], atol=1e-6)
    assert np.isfinite(pos).all() and np.isfinite(head).all()
    assert extras["trace_chosen_sample"].shape == (3, 3)  # 80 steps = 20 + 20 + 40: three plans
    assert {"trace_loss_agent_avoidance", "trace_loss_obstacle_avoidance", "trace_loss_social_groups"} <= set(extras)
    steps = np.linalg.norm(np.diff(pos, axis=1), axis=-1)
    assert steps.max() < 0.6  # no jumps at the replanning seams (< 6 m/s)
    again, _, _ = plan_trace(scene(), weights=weights, options=opts)
    np.testing.assert_array_equal(pos, again)
    other = scene()
    other.seed = 6
    assert not np.allclose(plan_trace(other, weights=weights, options=opts)[0], pos)


def test_option_checks(weights):
    with pytest.raises(ValueError, match="unknown option"):
        plan_trace(scene(), weights=weights, options={"sample": 3})
    with pytest.raises(ValueError, match="guidance mode"):
        plan_trace(scene(), weights=weights, options={"guidance_mode": "loud", "samples": 1, "steps": 2})
    with pytest.raises(ValueError, match="selection"):
        plan_trace(scene(), weights=weights, options={"selection": "best", "samples": 1, "steps": 2})
    # the command line passes the choice through
    from trace_pace_addon.cli import build_parser, planner_options
    args = build_parser().parse_args(["plan", "s.json", "--planner", "trace", "--out", "r.npz", "--selection", "scene"])
    assert planner_options(args) == {"selection": "scene"}


def test_histories_synthesised_or_taken_from_past():
    s = scene()
    tracks = P.Tracks.of(CrowdState.start(s), 31)
    assert tracks.available.all(axis=1)[[0, 2]].all()  # synthesised constant velocity
    np.testing.assert_allclose(tracks.points[0, -1], [0, 0])
    np.testing.assert_allclose(tracks.points[0, -11], [-1.2, 0], atol=1e-9)  # 1 s back at 1.2 m/s
    assert tracks.available[1].sum() == 11 and not tracks.available[1, :20].any()
    assert tracks.speed[1] == pytest.approx(1.0) and tracks.speed[0] == pytest.approx(1.2)
    ctx = P.build_context(tracks, np.full((3, 2), 0.6), maps.WorldRaster.from_scene(s), 31, 0.1)
    ego_b = ctx.ego_past[1].numpy()
    assert ego_b[-1, :2] == pytest.approx([0, 0]) and ego_b[-11, 0] == pytest.approx(-1.0, abs=0.08)  # came from behind
    assert (ego_b[:20] == 0).all()
    assert ctx.neigh_past.shape[1] == MODEL_NEIGHBOURS and ctx.neigh_past[0, :2, -1, 7].tolist() == [1, 1]


def aims(s, time, reached, start=None):
    """The planner's Targets for scene `s` at `time` with `reached` waypoints per agent."""
    raster = maps.WorldRaster.from_scene(s)
    spots = P.stand_spots(s, P.G.WalkableMap(raster))[0]
    start = s.positions() if start is None else start
    return P.targets(s, P.Routes(s), spots, start, time, reached, 52, 0.1)


def objectives(s, time, reached, start=None):
    gen = torch.Generator().manual_seed(0)
    return P.scene_objectives(s, maps.WorldRaster.from_scene(s), aims(s, time, reached, start), gen)


def test_objectives_follow_the_scene_guidance():
    s = scene()
    names = lambda objs: {o.name for o in objs}
    objs = objectives(s, 0.0, [0, 0, 0])
    # a's route: the untimed waypoint, then on toward the timed one (its points at the speed that is on time)
    assert names(objs) == {"waypoint", "timed_route", "agent_avoidance", "obstacle_avoidance", "social_groups"}
    wp = next(o for o in objs if o.name == "waypoint")
    assert wp.agents.tolist() == [True, False, False]  # 6.1 m < 5.2 s x 1.2 m/s: the any-time loss
    # the second waypoint is timed at 7.5 s: from t = 4 s it is 35 steps ahead, the at-time loss, with
    # its route still walked at the on-time pace (4.2 m from the first waypoint: 1.2 m/s)
    at_first = s.positions().copy()
    at_first[0] = [6, 1]
    objs = objectives(s, 4.0, [1, 0, 0], at_first)
    assert "final_at_time" in names(objs) and not {"waypoint", "waypoint_at_time"} & names(objs)
    assert next(o for o in objs if o.name == "final_at_time").unedited  # scored before the stop edit
    assert next(o for o in objs if o.name == "timed_route").agents.tolist() == [True, False, False]
    # still at the start, 9.5 m in 3.5 s (2.7 m/s) is beyond MAX_SPEED: late, it is aimed at any time
    objs = objectives(s, 4.0, [1, 0, 0])
    assert not {"waypoint_at_time", "final_at_time"} & names(objs)
    assert next(o for o in objs if o.name == "waypoint").agents.tolist() == [True, False, False]
    s2 = scene(agent_avoidance=False, social_groups=False, obstacle_avoidance=False, waypoints=False,
               target_speed=1.0, speed_limit=1.5, weights={"min_speed": 10.0, "target_speed": 5.0})
    objs = objectives(s2, 0.0, [0, 0, 0])
    assert names(objs) == {"target_speed", "speed_limit", "min_speed"}
    assert next(o for o in objs if o.name == "target_speed").weight == 5.0


def test_final_waypoint_gets_low_speed_after_arrival_then_the_stay_loss():
    s = scene()
    names = lambda objs: {o.name for o in objs}
    # the final waypoint (timed 7.5 s) from t = 4 s at the first one: at-time at step 34 and low speed after arrival
    at_first = s.positions().copy()
    at_first[0] = [6, 1]
    objs = objectives(s, 4.0, [1, 0, 0], at_first)
    assert next(o for o in objs if o.name == "arrival_speed").agents.tolist() == [True, False, False]
    assert "waypoint_stay" not in names(objs)
    objs = objectives(s, 0.0, [0, 0, 0])
    assert not {"waypoint_stay", "arrival_speed"} & names(objs)  # the first waypoint is not the last one
    objs = objectives(s, 8.0, [2, 0, 0])  # both reached
    assert next(o for o in objs if o.name == "waypoint_stay").agents.tolist() == [True, False, False]
    # the low-speed objective counts only from the first step within the radius on
    from trace_pace_addon.trace import guidance as G
    walk = torch.stack([0.12 * torch.arange(1, 21.0), torch.zeros(20)], -1)[None, None]
    v = torch.full((1, 1, 20), 1.2)
    after = G.speed_after_arrival(walk, v, torch.tensor([[2.4, 0.0]]), 0.5)  # within 0.5 m for the last 5 steps
    assert abs(after.item() - 1.2 * 5 / 20) < 1e-5
    # the stay loss: zero for a plan that stands on the goal from the arrival step, growing with speed
    goal = torch.tensor([[1.0, 0.0]])
    x = torch.linspace(0, 2, 20)
    moving = torch.stack([x, torch.zeros(20)], -1)[None, None]
    stopped = torch.stack([x.clamp(max=1.0), torch.zeros(20)], -1)[None, None]
    speed = lambda p: torch.cat([p[..., :1, 0] * 0, (p[..., 1:, :] - p[..., :-1, :]).norm(dim=-1) / 0.1], -1)
    step = torch.tensor([11])  # from the first step standing on the goal
    assert G.waypoint_stay(stopped, speed(stopped), goal, step).item() < 1e-3
    assert G.waypoint_stay(moving, speed(moving), goal, step).item() > 0.5


def test_an_agent_stops_at_its_last_waypoint_with_the_bundled_weights():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _stops_at_last_waypoint()
    finally:
        torch.set_num_threads(threads)


def _stops_at_last_waypoint():
    for seed in (1, 2):
        s = CrowdScene.from_dict({"version": 1, "duration": 10.0, "seed": seed, "agents": [
            {"id": "a", "position": [0, 0], "heading": 0.0, "speed": 1.2, "waypoints": [{"position": [3, 0]}]}]})
        pos, _, _ = plan_trace(s, options={"samples": 20, "steps": 10})  # the defaults (with 8, one seed in 6 walks off)
        last = pos[0, -31:]  # the last 3 s: at the waypoint (arrival may be late with an under-trained model)
        assert np.linalg.norm(last - [3, 0], axis=-1).max() < 0.5
        final = pos[0, -11:]  # the last second: standing on it
        assert np.linalg.norm(final - [3, 0], axis=-1).max() < 0.05
        assert np.linalg.norm(np.diff(final, axis=0), axis=-1).max() / 0.1 < 0.1
        # and no overshoot on the way: never more than 0.5 m past the waypoint
        assert pos[0, :, 0].max() < 3.5


def edit(s, reached, start, pos):
    """The planner's edit of agent 0's path (T, 2) (in place) from `start`, heading +x, standing."""
    head = np.zeros(len(pos))
    return P.edit_path(aims(s, 0.0, reached, start), 0, start[0], 0.0, 0.0, pos, head, 0.1,
                       lambda p: np.ones(len(p), bool))


def test_settling_onto_the_final_waypoint_decelerates_without_overshoot():
    s = CrowdScene.from_dict({"version": 1, "duration": 5.0, "agents": [
        {"id": "a", "position": [0, 0], "heading": 0.0, "waypoints": [{"position": [3, 0]}]}]})
    x = 0.12 * np.arange(1, 53)  # walking through the waypoint at 1.2 m/s
    pos = np.stack([x, np.zeros(52)], -1)
    held = edit(s, [0], np.zeros((1, 2)), pos)
    assert held < 52
    np.testing.assert_allclose(pos[held:], [[3, 0]] * (52 - held), atol=1e-9)
    assert (np.diff(pos[:, 0]) >= -1e-9).all() and pos[:, 0].max() <= 3 + 1e-9  # monotone, stops on it
    v = np.diff(pos[:, 0]) / 0.1
    assert np.abs(np.diff(v)).max() / 0.1 < 3.0  # no jump from walking speed to rest
    # a plan passing 1.5 m beside the waypoint and walking on turns in to it from its closest approach
    side = np.stack([x, np.full(52, 1.5)], -1)
    held = edit(s, [0], np.zeros((1, 2)), side)
    assert held < 52
    np.testing.assert_allclose(side[-1], [3.0, 0.0], atol=1e-9)
    assert np.linalg.norm(np.diff(side, axis=0), axis=-1).max() / 0.1 < 2.0  # walking, no jump
    # a plan still approaching (its closest point is its end) is left alone
    short = np.stack([x * 0.3, np.full(52, 2.0)], -1)
    before = short.copy()
    assert edit(s, [0], np.zeros((1, 2)), short) == 52
    np.testing.assert_array_equal(short, before)
    # an agent already within the radius stays (and settles onto the waypoint)
    pos2 = np.full((52, 2), 5.0)
    edit(s, [1], np.array([[2.8, 0.0]]), pos2)
    np.testing.assert_allclose(pos2[-1], [3, 0])
    assert np.linalg.norm(pos2 - [3, 0], axis=-1).max() <= 0.2 + 1e-9


def test_agents_standing_at_their_spot_keep_the_stop_edits_path_and_are_not_sampled():
    s = CrowdScene.from_dict({"version": 1, "duration": 5.0, "agents": [
        {"id": "here", "position": [3.3, 0], "heading": 0.0, "waypoints": [{"position": [3, 0]}]},
        {"id": "walking", "position": [0, 3], "heading": 0.0, "waypoints": [{"position": [6, 3]}]},
        {"id": "early", "position": [0, -3], "heading": 0.0,  # at a timed waypoint 4 s early: waits there
         "waypoints": [{"position": [0.2, -3], "time": 4.0}, {"position": [5, -3]}]},
        {"id": "idle", "position": [0, 6], "heading": 1.0}]})
    start, heading = s.positions(), np.array([0.0, 0.0, 0.0, 1.0])
    plan = aims(s, 0.0, [0, 0, 0, 0], start)
    fixed = P.standing(plan, start, heading, 52, 0.1)
    assert fixed.agents.tolist() == [True, False, False, False]
    path, head = fixed.positions[0], fixed.headings[0]
    # the stop edit of any sample of that agent gives the same path: settle onto the spot, then stand
    for sample in (np.zeros((52, 2)), np.random.default_rng(0).normal(size=(52, 2)) * 3):
        pos = sample.copy()
        edit(s, [0, 0, 0, 0], start, pos)
        np.testing.assert_allclose(pos, path)
    assert np.allclose(path[-1], plan.goal[0]) and np.allclose(head, 0.0)
    assert fixed.speeds[0, -1] == 0 and fixed.speeds[0].max() < 0.5
