"""CrowdResult: the .npz round trip, and rejection of files that do not hold together."""
from pathlib import Path

import numpy as np
import pytest

from trace_pace_addon.result import RESULT_VERSION, Bodies, CrowdResult, ResultError


def make_result(n=3, t=52):
    rng = np.random.default_rng(0)
    return CrowdResult(agent_ids=[f"a{i}" for i in range(n)], plan_dt=0.1,
                       plan_positions=rng.normal(size=(n, t, 2)), plan_headings=rng.normal(size=(n, t)),
                       planner="orca", seed=4, extras={"losses": rng.normal(size=(n, 20))})


def test_round_trip_without_pickle(tmp_path):
    r = make_result()
    path = r.save(tmp_path / "r.npz")
    with np.load(path, allow_pickle=False) as z:  # must be readable with pickling disabled
        assert {"agent_ids", "plan_dt", "plan_positions", "plan_headings"} <= set(z.files)
    again = CrowdResult.load(path)
    assert again.agent_ids == r.agent_ids and again.planner == "orca" and again.seed == 4
    np.testing.assert_array_equal(again.plan_positions, r.plan_positions)
    np.testing.assert_array_equal(again.extras["losses"], r.extras["losses"])
    assert not list(tmp_path.glob("*.part*"))


def test_motion_keys_round_trip(tmp_path):
    r = make_result(n=2)
    f = 5
    r.motion = {"fps": 30.0, "joint_names": [f"j{i}" for i in range(24)],
                "root_positions": np.zeros((2, f, 3)), "joint_quaternions": np.tile([1.0, 0, 0, 0], (2, f, 24, 1)),
                "joint_positions": np.zeros((2, f, 24, 3)), "body_shapes": np.ones((2, 10))}
    again = CrowdResult.load(r.save(tmp_path / "m.npz"))
    assert again.has_motion and again.motion["fps"] == 30.0 and again.motion["joint_names"][3] == "j3"
    assert again.motion["joint_quaternions"].shape == (2, f, 24, 4)


def test_rejects_bad_shapes_and_values(tmp_path):
    with pytest.raises(ResultError, match="plan_positions"):
        CrowdResult(agent_ids=["a", "b"], plan_dt=0.1, plan_positions=np.zeros((3, 4, 2)),
                    plan_headings=np.zeros((3, 4)))
    with pytest.raises(ResultError, match="non-finite"):
        CrowdResult(agent_ids=["a"], plan_dt=0.1, plan_positions=np.full((1, 4, 2), np.nan),
                    plan_headings=np.zeros((1, 4)))
    with pytest.raises(ResultError, match="unique"):
        CrowdResult(agent_ids=["a", "a"], plan_dt=0.1, plan_positions=np.zeros((2, 4, 2)),
                    plan_headings=np.zeros((2, 4)))
    r = make_result(n=1)
    r.motion = {"fps": 30.0, "root_positions": np.zeros((1, 5, 3))}
    with pytest.raises(ResultError, match="missing key"):
        r.validate()


def test_load_rejects_missing_keys_and_missing_file(tmp_path):
    np.savez(tmp_path / "x.npz", agent_ids=np.array(["a"]))
    with pytest.raises(ResultError, match="missing"):
        CrowdResult.load(tmp_path / "x.npz")
    with pytest.raises(ResultError, match="does not exist"):
        CrowdResult.load(tmp_path / "none.npz")


# ---------------------------------------------------------------- bodies (what a Blender bake needs)

V2_BODIES_FILE = Path(__file__).parent / "data" / "result_v2_bodies.npz"  # result.py at 3983039: bake_* extras


def bodies(n=2, v=6, k=2):
    rng = np.random.default_rng(5)
    return Bodies(rest_joints=rng.normal(size=(n, 24, 3)), vertices=rng.normal(size=(n, v, 3)),
                  faces=np.array([[0, 1, 2], [2, 3, v - 1]], dtype=np.int32),
                  joint_indices=rng.integers(0, 24, size=(v, k)).astype(np.int32), joint_weights=np.full((v, k), 1 / k))


def test_bodies_round_trip_under_their_own_keys(tmp_path):
    r = make_result(n=2)
    r.bodies = bodies()
    path = r.save(tmp_path / "b.npz")
    with np.load(path, allow_pickle=False) as z:
        assert int(z["version"]) == RESULT_VERSION == 3
        assert {f"bodies_{k}" for k in Bodies.KEYS} <= set(z.files)
        assert not [k for k in z.files if k.startswith("extra_bake_")]
        assert z["bodies_faces"].dtype == np.int32 and z["bodies_vertices"].dtype == np.float32
    again = CrowdResult.load(path)
    for key in Bodies.KEYS:
        np.testing.assert_array_equal(getattr(again.bodies, key), getattr(r.bodies, key))
    assert again.bodies.has_mesh and set(again.extras) == {"losses"}

    r.bodies = Bodies(rest_joints=r.bodies.rest_joints)  # rest skeletons only: rigs without bodies
    again = CrowdResult.load(r.save(tmp_path / "rest.npz"))
    assert not again.bodies.has_mesh and again.bodies.faces is None
    assert make_result().bodies is None and CrowdResult.load(make_result().save(tmp_path / "none.npz")).bodies is None


@pytest.mark.parametrize("change, key", [
    (lambda b: setattr(b, "rest_joints", np.zeros((3, 24, 3))), "bodies_rest_joints"),
    (lambda b: b.rest_joints.__setitem__((1, 4, 2), np.inf), "bodies_rest_joints"),
    (lambda b: setattr(b, "faces", None), "bodies_faces: missing"),
    (lambda b: setattr(b, "vertices", np.zeros((2, 6, 2))), "bodies_vertices"),
    (lambda b: b.vertices.__setitem__((0, 0, 0), np.nan), "bodies_vertices"),
    (lambda b: setattr(b, "faces", np.array([[0, 1, 6]])), "bodies_faces: indices must be in 0..5"),
    (lambda b: setattr(b, "faces", np.array([[0, -1, 2]])), "bodies_faces"),
    (lambda b: setattr(b, "faces", np.array([[0.0, 1.5, 2.0]])), "bodies_faces: expected integer"),
    (lambda b: setattr(b, "faces", np.array([0, 1, 2])), "bodies_faces"),
    (lambda b: setattr(b, "joint_indices", np.zeros((5, 2), np.int32)), "bodies_joint_indices"),
    (lambda b: b.joint_indices.__setitem__((3, 1), 24), "bodies_joint_indices: indices must be in 0..23"),
    (lambda b: setattr(b, "joint_weights", np.zeros((6, 3))), "bodies_joint_weights"),
    (lambda b: b.joint_weights.__setitem__((2, 0), np.nan), "bodies_joint_weights"),
])
def test_bodies_validation_names_the_bad_key(change, key):
    r = make_result(n=2)
    r.bodies = bodies()
    r.validate()
    change(r.bodies)
    with pytest.raises(ResultError, match=f"^{key}"):
        r.validate()


def test_bodies_are_checked_on_load_too(tmp_path):
    r = make_result(n=2)
    r.bodies = bodies()
    with np.load(r.save(tmp_path / "b.npz")) as z:
        arrays = dict(z)
    np.savez(tmp_path / "faces.npz", **{**arrays, "bodies_faces": np.array([[0, 1, 9]], np.int32)})
    with pytest.raises(ResultError, match="^bodies_faces: indices"):
        CrowdResult.load(tmp_path / "faces.npz")
    np.savez(tmp_path / "part.npz", **{k: v for k, v in arrays.items() if k != "bodies_joint_weights"})
    with pytest.raises(ResultError, match="^bodies_joint_weights: missing"):
        CrowdResult.load(tmp_path / "part.npz")
    np.savez(tmp_path / "rest.npz", **{k: v for k, v in arrays.items() if k != "bodies_rest_joints"})
    with pytest.raises(ResultError, match="^bodies_rest_joints: missing"):
        CrowdResult.load(tmp_path / "rest.npz")


def test_a_version_2_file_with_bake_extras_loads_into_bodies(tmp_path):
    r = CrowdResult.load(V2_BODIES_FILE)
    rng = np.random.default_rng(2)  # the arrays it was written with, in order
    n, t, f, v = 2, 6, 4, 6
    rng.normal(size=(n, t, 2)), rng.normal(size=(n, t))
    rng.normal(size=(n, f, 3)), rng.normal(size=(n, f, 24, 4)), rng.normal(size=(n, f, 24, 3)), rng.normal(size=(n, 10))
    assert r.version == 2 and r.bodies is not None and set(r.extras) == {"physics_fell"}
    np.testing.assert_array_equal(r.bodies.rest_joints, rng.normal(size=(n, 24, 3)).astype(np.float32))
    np.testing.assert_array_equal(r.bodies.vertices, rng.normal(size=(n, v, 3)).astype(np.float32))
    np.testing.assert_array_equal(r.bodies.faces, [[0, 1, 2], [2, 3, 4], [4, 5, 0], [1, 3, 5]])
    np.testing.assert_array_equal(r.bodies.joint_indices, rng.integers(0, 24, size=(v, 2)))
    np.testing.assert_array_equal(r.bodies.joint_weights, np.full((v, 2), 0.5))

    # Saved again, it is a version-3 file with the same bodies under their own keys.
    again = CrowdResult.load(r.save(tmp_path / "v3.npz"))
    assert again.version == 3 and set(again.extras) == {"physics_fell"}
    for key in Bodies.KEYS:
        np.testing.assert_array_equal(getattr(again.bodies, key), getattr(r.bodies, key))


def test_bad_bake_extras_of_a_version_2_file_are_named_as_the_file_has_them(tmp_path):
    with np.load(V2_BODIES_FILE) as z:
        arrays = dict(z)
    np.savez(tmp_path / "faces.npz", **{**arrays, "extra_bake_body_faces": np.array([[0, 1, 6]], np.int32)})
    with pytest.raises(ResultError, match="^extra_bake_body_faces: indices must be in 0..5"):
        CrowdResult.load(tmp_path / "faces.npz")
    np.savez(tmp_path / "rest.npz", **{k: a for k, a in arrays.items() if k != "extra_bake_rest_joints"})
    with pytest.raises(ResultError, match="^extra_bake_rest_joints: missing"):
        CrowdResult.load(tmp_path / "rest.npz")
    # in a version-3 file, a bake_ extra is only an extra
    np.savez(tmp_path / "v3.npz", **{**arrays, "version": np.int64(3)})
    r = CrowdResult.load(tmp_path / "v3.npz")
    assert r.bodies is None and "bake_rest_joints" in r.extras
