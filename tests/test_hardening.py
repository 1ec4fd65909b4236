"""Issue 14: every bad input a clear one-line error naming the field, every write atomic, files confined,
costs bounded. Each test reproduces one case of the issue."""
import copy
import json
import os
import zipfile

import numpy as np
import pytest

from trace_pace_addon import scene as scene_mod
from trace_pace_addon.result import STALE_PART_SECONDS, CrowdResult, ResultError, atomic_output
from trace_pace_addon.scene import CrowdScene, SceneError


def base():
    return {"version": 1, "duration": 2.0, "seed": 1,
            "agents": [{"id": "a", "position": [0.0, 0.0], "waypoints": [{"position": [3.0, 0.0]}]},
                       {"id": "b", "position": [0.0, 2.0]}]}


def rejects(data, *fragments, **kw):
    with pytest.raises(SceneError) as info:
        CrowdScene.from_dict(data, **kw)
    msg = str(info.value)
    assert "\n" not in msg
    for f in fragments:
        assert f in msg, f"{f!r} not in {msg!r}"
    return msg


def rejects_file(tmp_path, raw: bytes, *fragments):
    path = tmp_path / "scene.json"
    path.write_bytes(raw)
    with pytest.raises(SceneError) as info:
        CrowdScene.from_json(path)
    msg = str(info.value)
    for f in fragments:
        assert f in msg, f"{f!r} not in {msg!r}"
    return msg


# ---------------------------------------------------------------- JSON text


def test_huge_number_literals_name_the_field(tmp_path):
    text = json.dumps(base())
    rejects_file(tmp_path, text.replace('"duration": 2.0', '"duration": ' + "9" * 400).encode(), "duration")
    rejects_file(tmp_path, text.replace('"seed": 1', '"seed": ' + "1" * 5000).encode(), "seed")
    rejects_file(tmp_path, text.replace('"duration": 2.0', '"duration": 1' + "0" * 400 + ".5").encode(), "duration")


def test_huge_python_int_is_not_an_overflow():
    d = base()
    d["duration"] = 10 ** 400
    rejects(d, "duration")


def test_deep_nesting(tmp_path):
    rejects_file(tmp_path, b'{"version": 1, "agents": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", "nested too deeply")


@pytest.mark.parametrize("encoding", ["latin-1", "utf-16"])
def test_non_utf8_file(tmp_path, encoding):
    d = base()
    d["agents"][0]["id"] = "caf\u00e9"
    rejects_file(tmp_path, json.dumps(d, ensure_ascii=False).encode(encoding), "not UTF-8")


def test_utf8_with_bom_is_read(tmp_path):
    path = tmp_path / "s.json"
    path.write_bytes(b"\xef\xbb\xbf" + json.dumps(base()).encode())
    assert len(CrowdScene.from_json(path).agents) == 2


def test_duplicate_keys(tmp_path):
    text = json.dumps(base()).replace('"duration": 2.0', '"duration": 2.0, "duration": 3.0')
    rejects_file(tmp_path, text.encode(), "duplicate key 'duration'")


def test_version_true():
    d = base()
    d["version"] = True
    rejects(d, "version", "unknown version True")


# ---------------------------------------------------------------- ranges


@pytest.mark.parametrize("seed", [2 ** 63, 2 ** 32])
def test_seed_bounded(seed):
    d = base()
    d["seed"] = seed
    rejects(d, "seed", "MAX_SEED")


@pytest.mark.parametrize("duration", [0.01, 0.05])
def test_tiny_duration(duration):
    d = base()
    d["duration"] = duration
    rejects(d, "duration", "MIN_DURATION")


@pytest.mark.parametrize("field,value", [("position", [1e20, 0.0]), ("heading", 1e308)])
def test_absurd_agent_values(field, value):
    d = base()
    d["agents"][0][field] = value
    rejects(d, f"agents[0] (id 'a').{field}", "out of range")


def test_absurd_waypoint():
    d = base()
    d["agents"][0]["waypoints"] = [{"position": [1e300, 0.0]}]
    rejects(d, "agents[0] (id 'a').waypoints[0].position[0]", "out of range")


def test_scene_too_wide_for_the_map():
    d = base()
    d["agents"][1]["position"] = [490.0, 0.0]
    rejects(d, "MAX_SCENE_EXTENT")


def test_too_many_polygon_vertices():
    d = base()
    ring = [[100 + 5 * np.cos(t), 5 * np.sin(t)] for t in np.linspace(0, 2 * np.pi, 6000, endpoint=False)]
    d["obstacles"] = [{"polygon": ring}]
    rejects(d, "obstacles[0].polygon", "MAX_POLYGON_VERTICES")


def test_body_disk_on_obstacle_edge():
    d = base()
    d["obstacles"] = [{"polygon": [[0.1, -1.0], [2.0, -1.0], [2.0, 1.0], [0.1, 1.0]]}]
    rejects(d, "agents[0] (id 'a').position", "overlaps an obstacle")


# ---------------------------------------------------------------- ids


@pytest.mark.parametrize("bad,what", [("\ud800", "lone surrogate"), ("a\u0000", "control character"),
                                      ("x" * 1_000_000, "MAX_ID_LENGTH")])
def test_bad_ids(bad, what):
    d = base()
    d["agents"][1]["id"] = bad
    rejects(d, "agents[1].id", what)


def test_result_refuses_ids_it_cannot_store():
    ok = dict(plan_dt=0.1, plan_positions=np.zeros((2, 3, 2)), plan_headings=np.zeros((2, 3)))
    for ids in (["a", "a\u0000"], ["\ud800", "b"]):
        with pytest.raises(ResultError, match="agent_ids"):
            CrowdResult(agent_ids=ids, **ok)
    with pytest.raises(ResultError, match="seed"):
        CrowdResult(agent_ids=["a", "b"], seed=2 ** 63, **ok)


# ---------------------------------------------------------------- terrain


@pytest.mark.parametrize("value,what", [("1.5", "heights[0][1]"), (True, "heights[0][1]"),
                                        (1e308, "MAX_TERRAIN_HEIGHT")])
def test_terrain_heights_types_and_size(value, what):
    d = base()
    d["terrain"] = {"heights": [[0.0, value], [0.0, 0.0]]}
    rejects(d, "terrain.heights", what)


def test_complex_heightfield(tmp_path):
    np.save(tmp_path / "h.npy", np.ones((3, 3), dtype=complex))
    d = base()
    d["terrain"] = {"heightfield": "h.npy"}
    rejects(d, "terrain.heightfield", "real numbers", base_dir=tmp_path)


def test_forged_npy_header(tmp_path):
    np.save(tmp_path / "h.npy", np.zeros((2, 2)))
    raw = (tmp_path / "h.npy").read_bytes().replace(b"(2, 2)", b"(99999, 99999)".ljust(6))
    (tmp_path / "h.npy").write_bytes(raw)
    d = base()
    d["terrain"] = {"heightfield": "h.npy"}
    rejects(d, "terrain.heightfield", "h.npy", base_dir=tmp_path)


@pytest.mark.parametrize("path,what", [("a\u0000b.obj", "NUL"), ("x" * 300 + ".obj", "too long")])
def test_bad_terrain_paths(tmp_path, path, what):
    d = base()
    d["terrain"] = {"mesh": path}
    rejects(d, "terrain.mesh", what, base_dir=tmp_path)


def test_terrain_files_stay_in_the_scene_folder(tmp_path):
    (tmp_path / "scene").mkdir()
    (tmp_path / "ground.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "scene" / "link.obj").symlink_to(tmp_path / "ground.obj")
    d = base()
    for path in ("../ground.obj", str(tmp_path / "ground.obj"), "link.obj", "/etc/passwd.obj"):
        d["terrain"] = {"mesh": path}
        msg = rejects(d, "terrain.mesh", "outside the scene's folder", base_dir=tmp_path / "scene")
        assert "does not exist" not in msg  # no existence oracle for outside files
    d["terrain"] = {"mesh": "../ground.obj"}
    scene = CrowdScene.from_dict(d, base_dir=tmp_path / "scene", allow_outside_files=True)
    assert scene.terrain.mesh == str((tmp_path / "ground.obj").resolve())


def test_zip_and_other_suffixes_refused(tmp_path):
    with zipfile.ZipFile(tmp_path / "t.zip", "w") as z:
        z.writestr("a.obj", "v 0 0 0\n")
    d = base()
    d["terrain"] = {"mesh": "t.zip"}
    rejects(d, "terrain.mesh", "must end in", base_dir=tmp_path)


def test_gltf_buffer_outside_the_folder(tmp_path):
    (tmp_path / "scene").mkdir()
    (tmp_path / "secret.bin").write_bytes(b"secret contents" * 10)
    gltf = {"asset": {"version": "2.0"}, "buffers": [{"uri": "../secret.bin", "byteLength": 150}]}
    (tmp_path / "scene" / "t.gltf").write_text(json.dumps(gltf))
    d = base()
    d["terrain"] = {"mesh": "t.gltf"}
    msg = rejects(d, "terrain.mesh", "outside the scene's folder", base_dir=tmp_path / "scene")
    assert "secret contents" not in msg


def test_unreadable_mesh_error_does_not_echo_contents(tmp_path):
    from trace_pace_addon.terrain import Heightfield

    (tmp_path / "t.obj").write_text("SECRET-LINE 1 2 3\n")
    d = base()
    d["terrain"] = {"mesh": "t.obj"}
    scene = CrowdScene.from_dict(d, base_dir=tmp_path)
    try:
        Heightfield.from_terrain(scene.terrain)
    except SceneError as e:
        assert "SECRET" not in str(e)


# ---------------------------------------------------------------- costs


def test_validating_many_agents_needs_no_n_by_n_matrix():
    import tracemalloc

    n = 20_000
    side = int(np.ceil(np.sqrt(n)))
    agents = [{"id": f"a{i}", "position": [(i % side) * 1.0 - 70, (i // side) * 1.0 - 70]} for i in range(n)]
    tracemalloc.start()
    CrowdScene.from_dict({"version": 1, "duration": 1.0, "agents": agents})
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 400 * 2 ** 20, peak  # an N x N float matrix alone would be 3.2 GB


def test_overlap_still_reported_with_the_first_pair():
    d = base()
    d["agents"].append({"id": "c", "position": [0.3, 0.0]})
    rejects(d, "agents[2] (id 'c').position", "overlaps agent 'a'")


# ---------------------------------------------------------------- result files


def small_result():
    return CrowdResult(agent_ids=["a", "b"], plan_dt=0.1, plan_positions=np.zeros((2, 3, 2)),
                       plan_headings=np.zeros((2, 3)))


@pytest.mark.parametrize("damage", ["truncate", "flip", "empty", "header"])
def test_corrupt_result_files(tmp_path, damage):
    path = small_result().save(tmp_path / "r.npz")
    raw = bytearray(path.read_bytes())
    if damage == "truncate":
        raw = raw[: len(raw) // 2]
    elif damage == "flip":
        for k in range(60, len(raw) - 100, 7):
            raw[k] ^= 0xFF
    elif damage == "empty":
        raw = b""
    else:  # a forged header asking for a huge array, among the file's real members
        with zipfile.ZipFile(path) as z:
            members = {n: z.read(n) for n in z.namelist() if n != "plan_positions.npy"}
        with zipfile.ZipFile(path, "w") as z:
            for name, data in members.items():
                z.writestr(name, data)
            z.writestr("plan_positions.npy", b"\x93NUMPY\x01\x00v\x00{'descr': '<f8', 'fortran_order': False, "
                       b"'shape': (100000, 100000, 2), }".ljust(127) + b"\n")
        raw = path.read_bytes()
    path.write_bytes(bytes(raw))
    with pytest.raises(ResultError, match="r.npz"):
        CrowdResult.load(path)


def test_result_save_to_a_folder_is_refused(tmp_path):
    with pytest.raises(ResultError, match="is a folder"):
        small_result().save(tmp_path)


def test_atomic_output_keeps_the_old_file_on_failure(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_output(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]


def test_atomic_output_replaces_a_symlink_not_its_target(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("keep")
    link = tmp_path / "r.npz"
    link.symlink_to(victim)
    small_result().save(link)
    assert victim.read_text() == "keep"
    assert not link.is_symlink()
    assert CrowdResult.load(link).agent_ids == ["a", "b"]


def test_read_only_folder_is_one_clear_error(tmp_path):
    if os.geteuid() == 0:
        pytest.skip("root writes into read-only folders")
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        with pytest.raises(ResultError, match="cannot write"):
            small_result().save(folder / "r.npz")
    finally:
        folder.chmod(0o700)


# ---------------------------------------------------------------- worker and CLI: outputs


@pytest.fixture
def worker_main():
    import signal

    from trace_pace_addon import worker

    saved = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)

    def run(*args):
        return worker.main([str(a) for a in args])
    yield run
    signal.signal(signal.SIGINT, saved[0])
    signal.signal(signal.SIGTERM, saved[1])


def write_scene(tmp_path, data=None):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(data or base()))
    return path


def test_worker_failure_keeps_earlier_outputs(tmp_path, worker_main, capsys):
    src = small_result().save(tmp_path / "x.npz")
    before = src.read_bytes()
    # --from-result X --out X that fails (no motion for --bodies) must not delete X
    assert worker_main("--from-result", src, "--out", src, "--bodies") == 1
    assert src.read_bytes() == before
    # a failing scene run keeps an earlier --out and --usd
    (tmp_path / "old.usdc").write_bytes(b"old usd")
    bad = base()
    bad["agents"][1]["position"] = [0.1, 0.0]
    assert worker_main("--scene", write_scene(tmp_path, bad), "--out", src, "--usd", tmp_path / "old.usdc") == 1
    assert src.read_bytes() == before and (tmp_path / "old.usdc").read_bytes() == b"old usd"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    assert "overlaps agent" in capsys.readouterr().out


def test_worker_from_result_in_place(tmp_path, worker_main, capsys):
    src = small_result().save(tmp_path / "x.npz")
    assert worker_main("--from-result", src, "--out", src) == 0
    assert CrowdResult.load(src).agent_ids == ["a", "b"]


def test_worker_out_is_a_folder_refused_before_work(tmp_path, worker_main, capsys):
    (tmp_path / "out").mkdir()
    assert worker_main("--scene", write_scene(tmp_path), "--out", tmp_path / "out") == 1
    line = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert "--out" in line["error"] and "is a folder" in line["error"]
    assert (tmp_path / "out").is_dir()


def test_worker_seed_bounded(tmp_path, worker_main, capsys):
    assert worker_main("--scene", write_scene(tmp_path), "--out", tmp_path / "r.npz", "--seed", 2 ** 63) == 1
    assert "--seed" in json.loads(capsys.readouterr().out.splitlines()[-1])["error"]


def _scene_reaching_outside(tmp_path):
    """s/scene.json whose terrain is ../h.npy, a file beside its folder."""
    (tmp_path / "s").mkdir()
    np.save(tmp_path / "h.npy", np.zeros((3, 3)))
    d = base()
    d["terrain"] = {"heightfield": "../h.npy"}
    scene = tmp_path / "s" / "scene.json"
    scene.write_text(json.dumps(d))
    return scene


def test_worker_confines_scene_files_unless_allowed(tmp_path, worker_main, capsys):
    scene = _scene_reaching_outside(tmp_path)
    assert worker_main("--scene", scene, "--out", tmp_path / "r.npz") == 1
    assert "outside the scene's folder" in capsys.readouterr().out
    assert worker_main("--scene", scene, "--out", tmp_path / "r.npz", "--allow-outside-files") == 0


def test_worker_sigint_is_a_cancel_without_traceback(tmp_path):
    import signal
    import subprocess
    import sys

    n = 40
    agents = [{"id": f"a{i}", "position": [float(i % 8) * 2 - 8, float(i // 8) * 2 - 5],
               "waypoints": [{"position": [-(float(i % 8) * 2 - 8), -(float(i // 8) * 2 - 5)]}]} for i in range(n)]
    scene = write_scene(tmp_path, {"version": 1, "duration": 600.0, "agents": agents})
    out = tmp_path / "r.npz"
    out.write_bytes(b"earlier")
    proc = subprocess.Popen([sys.executable, "-m", "trace_pace_addon.worker", "--scene", str(scene), "--out",
                             str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = proc.stdout.readline()
    assert "progress" in first, first + proc.stderr.read()
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 2 and json.loads(stdout.splitlines()[-1]) == {"cancelled": True}
    assert "Traceback" not in stderr
    assert out.read_bytes() == b"earlier"


class _FakeMotionResult:
    has_motion = True
    motion = {}
    agent_ids = ["a"]


def test_write_usd_is_atomic(tmp_path, monkeypatch):
    import sys
    import types

    from trace_pace_addon.pipeline import write_usd

    target = tmp_path / "crowd.usdc"
    target.write_bytes(b"previous export")

    def failing(path, *a, **k):
        assert path != str(target) and path.endswith(".usdc") and os.path.dirname(path) == str(tmp_path)
        open(path, "wb").write(b"half")
        raise OSError(28, "No space left on device")

    monkeypatch.setitem(sys.modules, "trace_pace_addon.usd_writer", types.SimpleNamespace(write_crowd_usd=failing))
    with pytest.raises(ResultError, match="USD file .*No space left"):
        write_usd(_FakeMotionResult(), target)
    assert target.read_bytes() == b"previous export"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["crowd.usdc"]

    def works(path, *a, **k):
        open(path, "wb").write(b"new export")
    monkeypatch.setitem(sys.modules, "trace_pace_addon.usd_writer", types.SimpleNamespace(write_crowd_usd=works))
    write_usd(_FakeMotionResult(), target)
    assert target.read_bytes() == b"new export"


def test_usd_in_a_read_only_folder_is_one_line(tmp_path, monkeypatch):
    import tempfile

    from trace_pace_addon.pipeline import write_usd

    def denied(*a, **k):
        raise PermissionError(13, "Permission denied")
    monkeypatch.setattr(tempfile, "mkstemp", denied)
    with pytest.raises(ResultError, match="USD file .*cannot write in .*Permission denied"):
        write_usd(_FakeMotionResult(), tmp_path / "crowd.usdc")


def test_cli_errors_are_one_line(tmp_path, capsys):
    from trace_pace_addon.cli import main

    (tmp_path / "out").mkdir()
    scene = write_scene(tmp_path)
    assert main(["plan", str(scene), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--out" in err and "is a folder" in err
    assert main(["plan", str(scene), "--out", str(tmp_path / "r.npz"), "--seed", str(2 ** 63)]) == 2
    assert "--seed" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_bytes(json.dumps(base()).encode("utf-16"))
    assert main(["validate", str(bad)]) == 2
    assert "not UTF-8" in capsys.readouterr().err


def test_cli_failed_run_keeps_earlier_out(tmp_path, capsys):
    from trace_pace_addon.cli import main

    out = tmp_path / "r.npz"
    out.write_bytes(b"earlier")
    (tmp_path / "file").write_text("a file where the USD's folder should be")
    assert main(["animate", str(write_scene(tmp_path)), "--out", str(out), "--usd",
                 str(tmp_path / "file" / "c.usdc")]) == 2
    assert "USD file" in capsys.readouterr().err
    assert out.read_bytes() == b"earlier"  # the USD failed after planning: --out is not replaced


# ---------------------------------------------------------------- ORCA costs


def test_orca_many_vertex_obstacle_is_fast_and_routed_around():
    import time

    from trace_pace_addon.orca import plan_orca

    ring = [[5 * np.cos(t), 5 * np.sin(t)] for t in np.linspace(0, 2 * np.pi, 1000, endpoint=False)]
    scene = CrowdScene.from_dict({"version": 1, "duration": 20.0, "obstacles": [{"polygon": ring}], "agents": [
        {"id": "a", "position": [-8.0, 0.3], "waypoints": [{"position": [8.0, 0.0]}]},
        {"id": "b", "position": [8.0, 3.0], "waypoints": [{"position": [-8.0, -3.0]}]}]})
    start = time.perf_counter()
    pos, _ = plan_orca(scene)
    assert time.perf_counter() - start < 20  # was 45 s in RVO2's obstacle tree alone
    np.testing.assert_allclose(pos[:, -1], [[8.0, 0.0], [-8.0, -3.0]], atol=0.2)
    assert (np.linalg.norm(pos, axis=-1) > 5.0 + 0.3 - 0.05).all()  # never through the ring


def test_orca_sparse_roadmap_for_many_obstacles():
    import time

    import rvo2

    from trace_pace_addon.orca import ROADMAP_DENSE_NODES, _Roadmap, add_obstacles

    side = 25  # 625 squares, 2500 vertices
    obstacles = [[[x, y], [x + 1, y], [x + 1, y + 1], [x, y + 1]]
                 for k in range(side * side) for x, y in [((k % side) * 4.0, (k // side) * 4.0)]]
    sim = rvo2.PyRVOSimulator(1 / 60, 15, 10, 3.5, 3.5, 0.3, 2.0)
    add_obstacles(sim, obstacles)
    start = time.perf_counter()
    roadmap = _Roadmap(sim, obstacles, [], 0.3)
    assert len(roadmap.nodes) > ROADMAP_DENSE_NODES and roadmap.sparse
    goal = (side * 4.0 - 1.5, side * 4.0 - 1.5)
    costs = roadmap._node_costs(goal)
    assert time.perf_counter() - start < 20  # all pairs: 3 million visibility queries
    assert np.isfinite(costs).all()
    # shortest paths through the grid are close to the straight line (the corridors are straight)
    straight = np.hypot(*(roadmap.nodes - goal).T)
    assert (costs >= straight - 1e-9).all() and (costs <= 1.25 * straight + 2.0).all()


# ---------------------------------------------------------------- seeded fuzz (no hypothesis in the environment)

JUNK = [None, True, False, 0, -1, 1e308, -1e308, float("nan"), float("inf"), 10 ** 400, 2 ** 63, "", "x", "\ud800",
        "a\u0000", [], [[]], [1], [1, 2, 3], {}, {"x": 1}, [[0, 0], [1, 1]], 0.5, -0.5, 1e-300, "1.0", [None, None],
        [[1e20, 0], [0, 1e20], [1, 1]], 7, 600.0001, 2.5, [[0, 0], [1, 0], [1, 1]]]


def _leaves(value, path=()):
    yield path
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _leaves(v, path + (i,))


def _set(data, path, value):
    for key in path[:-1]:
        data = data[key]
    data[path[-1]] = value


def fuzz_base():
    d = base()
    d.update(groups=[["a", "b"]], obstacles=[{"polygon": [[2.0, 3.0], [4.0, 3.0], [4.0, 5.0]], "height": 1.0}],
             walkable=[[[-20, -20], [20, -20], [20, 20], [-20, 20]]],
             guidance={"social_distance": 0.2, "weights": {"waypoint": 1.0}},
             terrain={"heights": [[0.0, 0.1], [0.2, 0.3]], "origin": [-1, -1], "cell": 0.5})
    d["agents"][0].update(past=[[-0.1, 0.0], [0.0, 0.0]], body={"height": 1.7, "gender": "male", "radius": 0.3})
    d["agents"][0]["waypoints"][0]["time"] = 1.5
    return d


def test_fuzz_scene_dicts_end_in_success_or_one_line():
    rng = np.random.default_rng(14)
    for trial in range(600):
        d = copy.deepcopy(fuzz_base())
        for _ in range(int(rng.integers(1, 4))):
            paths = [p for p in _leaves(d) if p]
            path = paths[int(rng.integers(len(paths)))]
            choice = rng.random()
            if choice < 0.8:
                _set(d, path, copy.deepcopy(JUNK[int(rng.integers(len(JUNK)))]))
            elif isinstance(path[-1], str):
                parent = d
                for key in path[:-1]:
                    parent = parent[key]
                del parent[path[-1]]
        try:
            CrowdScene.from_dict(d)
        except SceneError as e:
            assert "\n" not in str(e) and len(str(e)) < 400, (trial, str(e)[:500])


def test_fuzz_scene_bytes_end_in_success_or_one_line(tmp_path):
    rng = np.random.default_rng(15)
    raw = json.dumps(fuzz_base()).encode()
    path = tmp_path / "s.json"
    for trial in range(300):
        b = bytearray(raw)
        for _ in range(int(rng.integers(1, 6))):
            b[int(rng.integers(len(b)))] = int(rng.integers(256))
        path.write_bytes(bytes(b))
        try:
            CrowdScene.from_json(path)
        except SceneError as e:
            assert "\n" not in str(e), (trial, str(e)[:500])


def test_fuzz_result_bytes_end_in_success_or_result_error(tmp_path):
    rng = np.random.default_rng(16)
    raw = small_result().save(tmp_path / "r.npz").read_bytes()
    path = tmp_path / "f.npz"
    for trial in range(200):
        b = bytearray(raw)
        if rng.random() < 0.3:
            b = b[: int(rng.integers(len(b)))]
        for _ in range(int(rng.integers(1, 8))):
            if b:
                b[int(rng.integers(len(b)))] = int(rng.integers(256))
        path.write_bytes(bytes(b))
        try:
            CrowdResult.load(path)
        except ResultError:
            pass


def test_fuzz_worker_arguments_end_in_one_json_line(tmp_path, worker_main, capsys):
    rng = np.random.default_rng(17)
    scene = write_scene(tmp_path)
    small_result().save(tmp_path / "x.npz")
    pool = ["--scene", str(scene), "--from-result", str(tmp_path / "x.npz"), "--out", str(tmp_path / "o.npz"),
            str(tmp_path), "--usd", "a.abc", "--seed", "-1", str(2 ** 70), "--bodies", "--planner", "nope",
            "--motion", "none", "--samples", "0", "\udcff", "--steps", "x", "--allow-outside-files"]
    for trial in range(60):
        args = [pool[int(k)] for k in rng.integers(len(pool), size=int(rng.integers(0, 7)))]
        code = worker_main(*args)
        lines = capsys.readouterr().out.splitlines()
        assert code in (0, 1, 2) and lines, (trial, args)
        assert set(json.loads(lines[-1])) & {"result", "error", "cancelled"}, (trial, args, lines[-1])


# ---------------------------------------------------------------- fault injection


def test_full_disk_keeps_the_earlier_result(tmp_path):
    """A size-limited process (RLIMIT_FSIZE, as a full disk: writes fail with EFBIG) cannot replace --out."""
    import resource
    import signal
    import subprocess
    import sys

    agents = [{"id": f"a{i}", "position": [float(i), 0.0], "waypoints": [{"position": [float(i), 20.0]}]}
              for i in range(30)]
    scene = write_scene(tmp_path, {"version": 1, "duration": 20.0, "agents": agents})
    out = tmp_path / "r.npz"
    out.write_bytes(b"earlier")

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))

    proc = subprocess.run([sys.executable, "-m", "trace_pace_addon.worker", "--scene", str(scene), "--out", str(out)],
                          capture_output=True, text=True, preexec_fn=limit, timeout=120)
    last = json.loads(proc.stdout.splitlines()[-1])
    assert proc.returncode == 1 and "--out" in last["error"] and "cannot write" in last["error"], last
    assert out.read_bytes() == b"earlier"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.npz", "scene.json"]


def test_kill_9_during_a_write_keeps_the_earlier_file(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    target = tmp_path / "r.npz"
    target.write_bytes(b"earlier")
    code = ("import sys, time\nfrom trace_pace_addon.result import atomic_output\n"
            "with atomic_output(sys.argv[1]) as tmp:\n    f = open(tmp, 'wb')\n"
            "    while True:\n        f.write(b'x' * 1000); f.flush(); print('w', flush=True); time.sleep(0.01)\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(target)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "w"
    time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert target.read_bytes() == b"earlier"
    # the killed writer's temporary file is removed by the next write of that file once it is stale
    left = list(tmp_path.glob(".r.npz.*.part.npz"))
    assert len(left) == 1
    fresh = tmp_path / ".r.npz.fresh.part.npz"  # another writer's, still young: kept
    fresh.write_bytes(b"x")
    old = time.time() - 2 * STALE_PART_SECONDS
    os.utime(left[0], (old, old))
    with atomic_output(target) as tmp:
        tmp.write_bytes(b"new")
    assert target.read_bytes() == b"new"
    assert not left[0].exists() and fresh.exists()


def test_worker_write_usd_is_atomic(tmp_path, monkeypatch):
    import sys
    import types

    from trace_pace_addon import worker

    target = tmp_path / "crowd.usda"
    target.write_bytes(b"previous export")

    def failing(path, *a, **k):
        assert path != str(target) and path.endswith(".usda")
        open(path, "wb").write(b"half")
        raise RuntimeError("killed")

    monkeypatch.setitem(sys.modules, "trace_pace_addon.usd_writer", types.SimpleNamespace(write_crowd_usd=failing))
    with pytest.raises(RuntimeError):
        worker.write_usd(_FakeMotionResult(), target)
    assert target.read_bytes() == b"previous export"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["crowd.usda"]


def test_heightfield_npz_forged_header_and_atomic_save(tmp_path):
    from trace_pace_addon.terrain import Heightfield

    hf = Heightfield((0.0, 0.0), 0.5, np.zeros((3, 3)))
    path = tmp_path / "hf.npz"
    hf.save(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hf.npz"]
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("heights.npy", b"\x93NUMPY\x01\x00v\x00{'descr': '<f8', 'fortran_order': False, "
                   b"'shape': (100000, 100000), }".ljust(127) + b"\n")
    with pytest.raises(ResultError, match="heights"):
        Heightfield.load(path)


def test_cli_plot_written_atomically(tmp_path, capsys):
    from trace_pace_addon.cli import main

    plot = tmp_path / "p.png"
    assert main(["plan", str(write_scene(tmp_path)), "--out", str(tmp_path / "r.npz"), "--plot", str(plot)]) == 0
    assert plot.read_bytes()[:4] == b"\x89PNG"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.png", "r.npz", "scene.json"]


def _failing_savefig(monkeypatch, folder):
    """Figure.savefig that writes half a picture beside its target, then finds the disk full."""
    from matplotlib.figure import Figure

    def full_disk(self, fname, *a, **k):
        assert os.path.dirname(fname) == str(folder) and str(fname).endswith(".png")
        open(fname, "wb").write(b"\x89PNG half")
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(Figure, "savefig", full_disk)


def test_pictures_are_written_atomically(tmp_path, monkeypatch):
    from types import SimpleNamespace

    from trace_pace_addon.plot import plot_motion_preview, plot_scene

    scene = CrowdScene.from_dict(base())
    plan, preview = tmp_path / "plan.png", tmp_path / "preview.png"
    plan.write_bytes(b"earlier plan")
    preview.write_bytes(b"earlier preview")
    motion = SimpleNamespace(motion={"joint_positions": np.random.default_rng(0).normal(size=(2, 5, 24, 3)), "fps": 30},
                             extras={})
    _failing_savefig(monkeypatch, tmp_path)
    with pytest.raises(ResultError, match="picture .*plan.png.*No space left"):
        plot_scene(scene, np.zeros((2, 3, 2)), plan)
    with pytest.raises(ResultError, match="picture .*preview.png.*No space left"):
        plot_motion_preview(scene, motion, preview)
    assert plan.read_bytes() == b"earlier plan" and preview.read_bytes() == b"earlier preview"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plan.png", "preview.png"]
    monkeypatch.undo()
    assert plot_scene(scene, np.zeros((2, 3, 2)), plan) == plan and plan.read_bytes()[:4] == b"\x89PNG"
    assert plot_motion_preview(scene, motion, preview) == preview and preview.read_bytes()[:4] == b"\x89PNG"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plan.png", "preview.png"]


def test_demo_pictures_keep_earlier_ones_on_a_full_disk(tmp_path, monkeypatch, capsys):
    from trace_pace_addon import pipeline
    from trace_pace_addon.cli import main

    monkeypatch.setattr(pipeline, "default_scene", lambda: CrowdScene.from_dict(base()))  # small and quick
    (tmp_path / "plan.png").write_bytes(b"earlier demo")
    _failing_savefig(monkeypatch, tmp_path)
    assert main(["demo", "--out", str(tmp_path), "--planner", "orca", "--no-physics"]) == 2
    assert "plan.png" in capsys.readouterr().err
    assert (tmp_path / "plan.png").read_bytes() == b"earlier demo"
    assert not [p.name for p in tmp_path.iterdir() if ".part" in p.name]


def test_cli_truncated_weights_are_one_line(tmp_path, capsys):
    import shutil

    from trace_pace_addon.cli import REPO_ROOT, main

    bundled = REPO_ROOT / "assets" / "trace"
    if not (bundled / "trace.pt").is_file():
        pytest.skip("no bundled TRACE weights")
    shutil.copy(bundled / "config.json", tmp_path / "config.json")
    (tmp_path / "trace.pt").write_bytes((bundled / "trace.pt").read_bytes()[:1000])
    out = tmp_path / "r.npz"
    code = main(["plan", str(write_scene(tmp_path)), "--planner", "trace", "--weights", str(tmp_path / "trace.pt"),
                 "--out", str(out)])
    err = capsys.readouterr().err
    assert code in (1, 2) and "Traceback" not in err and err.strip().count("\n") == 0, err
    assert not out.exists()


def test_cli_allow_outside_files(tmp_path, capsys):
    from trace_pace_addon.cli import main

    scene = _scene_reaching_outside(tmp_path)
    assert main(["validate", str(scene)]) == 2
    assert "--allow-outside-files" in capsys.readouterr().err
    assert main(["validate", str(scene), "--allow-outside-files"]) == 0


def test_obj_materials_are_not_read(tmp_path, monkeypatch):
    import builtins

    from trace_pace_addon.terrain import Heightfield

    (tmp_path / "s").mkdir()
    (tmp_path / "secret.mtl").write_text("newmtl x\n")
    (tmp_path / "s" / "t.obj").write_text("mtllib ../secret.mtl\nusemtl x\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    d = base()
    d["terrain"] = {"mesh": "t.obj", "cell": 0.5}
    scene = CrowdScene.from_dict(d, base_dir=tmp_path / "s")
    opened = []
    real_open = builtins.open

    def spy(file, *a, **k):
        opened.append(str(file))
        return real_open(file, *a, **k)
    monkeypatch.setattr(builtins, "open", spy)
    Heightfield.from_terrain(scene.terrain)
    assert not any("secret" in f for f in opened), opened


def _file_size_limit(limit: int):
    """A child's RLIMIT_FSIZE: its writes past `limit` bytes fail with EFBIG, like a full disk (Python ignores
    SIGXFSZ)."""
    import resource
    return lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))


def test_a_full_disk_keeps_earlier_outputs_with_one_line(tmp_path):
    import subprocess
    import sys

    out, usd = tmp_path / "r.npz", tmp_path / "c.usdc"
    cmd = [sys.executable, "-m", "trace_pace_addon", "animate", str(write_scene(tmp_path)), "--out", str(out),
           "--usd", str(usd)]
    subprocess.run(cmd, check=True, capture_output=True)
    sizes, before = (out.stat().st_size, usd.stat().st_size), (out.read_bytes(), usd.read_bytes())
    assert sizes[0] < sizes[1]
    # the result, then the USD file (written after it), finds the disk full
    for limit, what in ((sizes[0] // 2, "--out"), ((sizes[0] + sizes[1]) // 2, "USD file")):
        run = subprocess.run(cmd, capture_output=True, text=True, preexec_fn=_file_size_limit(limit))
        assert run.returncode == 2 and "Traceback" not in run.stderr and "Exception ignored" not in run.stderr
        last = run.stderr.strip().splitlines()[-1]
        assert last.startswith(f"error: {what} ") and "File too large" in last, last
        assert (out.read_bytes(), usd.read_bytes()) == before
        assert sorted(p.name for p in tmp_path.iterdir()) == ["c.usdc", "r.npz", "scene.json"]


def test_a_mesh_too_large_for_its_height_grid_names_the_field(tmp_path):
    from trace_pace_addon.terrain import Heightfield

    (tmp_path / "ground.obj").write_text("v 0 0 0\nv 99999 0 0\nv 0 99999 0\nf 1 2 3\n")
    d = base()
    d["terrain"] = {"mesh": "ground.obj"}
    scene = CrowdScene.from_json(write_scene(tmp_path, d))
    with pytest.raises(SceneError, match="terrain.mesh: .*ground.obj.* height grid .*MAX_TERRAIN_POINTS.*terrain.cell"):
        Heightfield.from_terrain(scene.terrain)
