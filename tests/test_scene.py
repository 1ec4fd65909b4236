"""CrowdScene: round trip and every validation case the Foundation issue lists."""
import copy
import json
import math

import numpy as np
import pytest

from trace_pace_addon.scene import CrowdScene, SceneError


def base_scene():
    return {
        "version": 1, "duration": 10.0, "fps": 30, "seed": 3,
        "agents": [
            {"id": "a0", "position": [0.0, 0.0], "heading": 0.0, "speed": 1.2,
             "past": [[-0.2, 0.0], [-0.1, 0.0], [0.0, 0.0]],
             "waypoints": [{"position": [5.0, 0.0], "time": None}, {"position": [8.0, 2.0], "time": 8.0}],
             "body": {"height": 1.75, "gender": "neutral"}},
            {"id": "a1", "position": [0.0, 1.0], "heading": math.pi / 2},
        ],
        "groups": [["a0", "a1"]],
        "obstacles": [{"polygon": [[2.0, 3.0], [4.0, 3.0], [4.0, 5.0], [2.0, 5.0]], "height": 2.0}],
        "walkable": [[[-20, -20], [20, -20], [20, 20], [-20, 20]]],
        "terrain": None,
        "guidance": {"waypoints": True, "obstacle_avoidance": True, "agent_avoidance": True,
                     "social_groups": True, "social_distance": 0.2, "target_speed": None, "speed_limit": 2.0},
    }


def rejects(data, *fragments, base_dir=None):
    with pytest.raises(SceneError) as info:
        CrowdScene.from_dict(data, base_dir=base_dir)
    msg = str(info.value)
    for f in fragments:
        assert f in msg, f"{f!r} not in {msg!r}"
    return msg


def test_round_trip_through_json(tmp_path):
    scene = CrowdScene.from_dict(base_scene())
    path = tmp_path / "scene.json"
    scene.to_json(path)
    again = CrowdScene.from_json(path)
    assert again == scene
    assert again.agents[0].waypoints[1].time == 8.0
    assert again.agents[1].speed == 1.2  # default filled in
    assert again.guidance.speed_limit == 2.0
    np.testing.assert_array_equal(again.group_index(), [0, 0])


def test_unknown_and_missing_version():
    d = base_scene()
    d["version"] = 2
    rejects(d, "version", "unknown version 2")
    del d["version"]
    rejects(d, "version", "missing")


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), "1.0", None, True])
def test_non_finite_or_non_numeric_position(bad):
    d = base_scene()
    d["agents"][1]["position"] = [0.0, bad]
    rejects(d, "agents[1] (id 'a1').position[1]")


def test_missing_position_names_agent():
    d = base_scene()
    del d["agents"][0]["position"]
    rejects(d, "agents[0] (id 'a0').position", "missing")


def test_duplicate_ids():
    d = base_scene()
    d["agents"][1]["id"] = "a0"
    rejects(d, "agents[1].id", "duplicate id 'a0'")


def test_group_member_missing_and_group_of_one():
    d = base_scene()
    d["groups"] = [["a0", "ghost"]]
    rejects(d, "groups[0]", "'ghost' does not exist")
    d["groups"] = [["a0"]]
    rejects(d, "groups[0]", "at least two")


def test_agent_inside_obstacle():
    d = base_scene()
    d["agents"][1]["position"] = [3.0, 4.0]
    rejects(d, "agents[1] (id 'a1').position", "inside an obstacle (obstacles[0])")


def test_waypoint_inside_obstacle():
    d = base_scene()
    d["agents"][0]["waypoints"][0]["position"] = [3.5, 3.5]
    rejects(d, "agents[0] (id 'a0').waypoints[0].position", "inside an obstacle (obstacles[0])")


def test_the_obstacle_it_is_inside_is_named():
    d = base_scene()
    d["obstacles"].insert(0, {"polygon": [[20, 20], [21, 20], [21, 21]], "height": 1.0})
    d["agents"][0]["waypoints"][0]["position"] = [3.5, 3.5]
    rejects(d, "agents[0] (id 'a0').waypoints[0].position", "inside an obstacle (obstacles[1])")


def test_agent_outside_walkable_area():
    d = base_scene()
    d["agents"][1]["position"] = [30.0, 0.0]
    rejects(d, "agents[1] (id 'a1').position", "outside the walkable area")


def test_overlapping_agents():
    d = base_scene()
    d["agents"][1]["position"] = [0.3, 0.0]
    rejects(d, "agents[1] (id 'a1').position", "overlaps agent 'a0'")


def test_self_intersecting_polygon():
    d = base_scene()
    d["obstacles"][0]["polygon"] = [[2, 3], [4, 5], [4, 3], [2, 5]]  # bow tie
    rejects(d, "obstacles[0].polygon", "Self-intersection")


def test_degenerate_polygon():
    d = base_scene()
    d["obstacles"][0]["polygon"] = [[2, 3], [3, 3], [4, 3]]
    rejects(d, "obstacles[0].polygon", "degenerate")
    d["obstacles"][0]["polygon"] = [[2, 3], [3, 3]]
    rejects(d, "obstacles[0].polygon", "at least 3")


@pytest.mark.parametrize("field,value", [("duration", 0.0), ("duration", -1.0), ("duration", 1e6),
                                         ("fps", 0), ("fps", 1000), ("fps", 29.97)])
def test_duration_and_fps_range(field, value):
    d = base_scene()
    d[field] = value
    rejects(d, field)


def test_terrain_file_must_exist(tmp_path):
    d = base_scene()
    d["terrain"] = {"mesh": "ground.obj"}
    rejects(d, "terrain.mesh", "'ground.obj' does not exist", base_dir=tmp_path)
    (tmp_path / "ground.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    scene = CrowdScene.from_dict(d, base_dir=tmp_path)
    assert scene.terrain.mesh == str((tmp_path / "ground.obj").resolve())


def test_scene_file_must_exist(tmp_path):
    with pytest.raises(SceneError, match="does not exist"):
        CrowdScene.from_json(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{ not json")
    with pytest.raises(SceneError, match="not valid JSON"):
        CrowdScene.from_json(bad)


def test_unknown_field_and_no_agents():
    d = base_scene()
    d["agents"][0]["sped"] = 1.0
    rejects(d, "agents[0]", "unknown field(s) sped")
    d = base_scene()
    d["agents"] = []
    rejects(d, "agents", "at least one agent")


def test_past_must_end_at_position_and_times_increase():
    d = base_scene()
    d["agents"][0]["past"] = [[-1.0, 0.0], [-0.5, 0.0]]
    rejects(d, "agents[0] (id 'a0').past", "must end at")
    d = base_scene()
    d["agents"][0]["waypoints"] = [{"position": [1, 0], "time": 5.0}, {"position": [2, 0], "time": 4.0}]
    rejects(d, "agents[0] (id 'a0').waypoints", "must increase")
    d["agents"][0]["waypoints"] = [{"position": [1, 0], "time": 50.0}]
    rejects(d, "agents[0] (id 'a0').waypoints[0].time", "out of range")


def test_never_half_loads():
    """A failure anywhere leaves the input dict untouched and returns nothing."""
    d = base_scene()
    d["guidance"]["social_distance"] = -1
    before = copy.deepcopy(d)
    rejects(d, "guidance.social_distance")
    assert d == before


def test_cli_reports_bad_scene_in_one_line(tmp_path, capsys):
    from trace_pace_addon.cli import main
    d = base_scene()
    d["agents"][1]["position"] = [3.0, 4.0]
    path = tmp_path / "s.json"
    path.write_text(json.dumps(d))
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "inside an obstacle" in err and "Traceback" not in err
    path.write_text(json.dumps(base_scene()))
    assert main(["validate", str(path)]) == 0
