"""Plan / Animate / Apply / Export / Clear through the engine worker, and every bad-input case, with bpy 5.0.1."""
import subprocess
import sys

from blender_session import run_bpy

BUILD = '''
from bl_ext.user_default.trace_pace.operators import crowd_objects
scene = bpy.context.scene
settings = scene.trace_pace
settings.duration = 3.0
bpy.data.objects.remove(bpy.data.objects["Cube"])
prefs = bpy.context.preferences.addons["bl_ext.user_default.trace_pace"].preferences

def plan_objects():
    return sorted(o.name for o in bpy.data.collections["Crowd Plans"].objects)
'''


def test_bad_input_is_reported_and_changes_nothing(tmp_path):
    bare = tmp_path / "bare_venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(bare)], check=True)
    run_bpy(BUILD + '''
before = snapshot()
expect_error(bpy.ops.crowd.plan, "No agents")
expect_error(bpy.ops.crowd.animate, "No agents")
assert snapshot() == before

a = agent(-3.0, 0.0, goal=(3.0, 0.0))
b = agent(0.0, 3.0, heading=-1.57, goal=(0.0, -3.0))

# The engine interpreter from TRACE_PACE_PYTHON lacks the dependencies: named, nothing runs.
before = snapshot()
msg = expect_error(bpy.ops.crowd.plan, "bare_venv", "lacks", "numpy")
# A preference pointing nowhere.
prefs.python_path = "/nonexistent/python3"
expect_error(bpy.ops.crowd.animate, "/nonexistent/python3", "not an executable")
prefs.python_path = sys.executable
assert bpy.ops.crowd.check_engine() == {'FINISHED'}

# TRACE without its weights file.
settings.planner = 'trace'
prefs.trace_weights = "/nonexistent/trace.pt"
expect_error(bpy.ops.crowd.plan, "/nonexistent/trace.pt", "does not exist")
settings.planner = 'orca'

# A group of one.
a.trace_pace.group = "solo"
expect_error(bpy.ops.crowd.plan, a.name, "solo", "only one member")
a.trace_pace.group = ""

# Obstacles: an agent inside one, then a waypoint inside one (found by the engine, named here).
bpy.ops.mesh.primitive_cube_add(size=2.0, location=(-3.0, 0.0, 1.0))
box = bpy.context.active_object
box.name = "Kiosk"
coll = bpy.data.collections.new("Obstacles")
scene.collection.children.link(coll)
for c in box.users_collection:
    c.objects.unlink(box)
coll.objects.link(box)
settings.obstacles = coll
before = snapshot()
expect_error(bpy.ops.crowd.plan, f"Agent '{a.name}'", "inside obstacle 'Kiosk'")
box.location = (3.0, 0.0, 1.0)
wp = crowd_objects.waypoints_of(a, scene)[0]
expect_error(bpy.ops.crowd.animate, f"Waypoint '{wp.name}'", "inside obstacle 'Kiosk'")  # names the obstacle
box.location = (-1.8, 0.0, 1.0)   # a's body (0.3 m) overlaps it
expect_error(bpy.ops.crowd.plan, f"Agent '{a.name}'", "overlaps obstacle 'Kiosk' (")
box.location = (10.0, 10.0, 1.0)
# A flat plane among the obstacles is refused by name (it used to become a 1 cm obstacle).
bpy.ops.mesh.primitive_plane_add(size=1.0, location=(8.0, 8.0, 0.0))
rug = bpy.context.active_object
rug.name = "Rug"
for c in rug.users_collection:
    c.objects.unlink(rug)
coll.objects.link(rug)
expect_error(bpy.ops.crowd.plan, "Obstacle 'Rug'", "flat", "Terrain")
bpy.data.batch_remove([rug, rug.data])

# Off the terrain.
bpy.ops.mesh.primitive_plane_add(size=8.0, location=(0.0, 0.0, 0.0))
ground = bpy.context.active_object
settings.terrain = ground
wp.location = (30.0, 0.0, 0.0)
expect_error(bpy.ops.crowd.plan, wp.name, "off the terrain")
a.location = (-30.0, 0.0, 0.0)
expect_error(bpy.ops.crowd.plan, a.name, "off the terrain")
after = snapshot()
for key in ("meshes", "armatures", "actions", "curves"):
    assert after[key] == before[key] + (["Plane"] if key == "meshes" else []), key
assert "Crowd" not in after["collections"] and "Crowd Plans" not in after["collections"]

# A result file that is not one.
Path("junk.npz").write_bytes(b"not a zip")
expect_error(bpy.ops.crowd.apply_result, "junk.npz", filepath=str(Path("junk.npz").resolve()))
expect_error(bpy.ops.crowd.export_usd, "no baked crowd", "press Animate", filepath=str(Path("x.usdc").resolve()))
expect_error(bpy.ops.crowd.export_usd, ".usdc", filepath=str(Path("x.abc").resolve()))
print("OK")
''', tmp_path, env={"TRACE_PACE_PYTHON": str(bare / "bin" / "python")})


def test_plan_animate_export_apply_clear(tmp_path):
    run_bpy(BUILD + '''
import os
from bl_ext.user_default.trace_pace.trace_pace_addon.result import CrowdResult
a = agent(-3.0, 0.0, goal=(3.0, 0.5))
b = agent(0.0, 3.0, heading=-1.57, goal=(0.0, -3.0))
c = agent(3.0, -2.0, heading=3.14, goal=(-3.0, -2.0))
b.trace_pace.group = c.trace_pace.group = "pair"
settings.duration = 6.0
bpy.ops.mesh.primitive_plane_add(size=20.0, location=(0.0, 0.0, 0.0))
settings.terrain = bpy.context.active_object

assert bpy.ops.crowd.plan() == {'FINISHED'}
# Repeat Last / Adjust Last Operation re-run only registered operators, through `execute`, synchronously
# (freezing the UI while TRACE runs): Plan and Animate are not registered, yet still one undo step each.
# (The window manager's operator history itself is empty without a window, so the flags are what can be checked.)
for op_class in (bpy.types.CROWD_OT_plan, bpy.types.CROWD_OT_animate):
    assert 'REGISTER' not in op_class.bl_options and 'UNDO' in op_class.bl_options
assert plan_objects() == sorted(f"{o.name} plan" for o in (a, b, c))
spline = bpy.data.objects[f"{a.name} plan"].data.splines[0]
start, end = spline.points[0].co, spline.points[len(spline.points) - 1].co
assert abs(start.x + 3.0) < 0.05 and abs(start.y) < 0.05 and end.x > 1.0  # walked toward its goal
assert "Crowd" not in bpy.data.collections  # plan bakes nothing

# Re-plan after an edit replaces the curves.
crowd_objects.waypoints_of(a, scene)[0].location = (-3.0, 3.0, 0.0)
assert bpy.ops.crowd.plan() == {'FINISHED'}
assert plan_objects() == sorted(f"{o.name} plan" for o in (a, b, c))
end = bpy.data.objects[f"{a.name} plan"].data.splines[0].points[-1].co
assert end.y > 1.0

assert bpy.ops.crowd.animate() == {'FINISHED'}
rigs = sorted(o.name for o in bpy.data.collections["Crowd"].objects if o.type == 'ARMATURE')
assert rigs == sorted(f"{o.name} rig" for o in (a, b, c))
assert len([o for o in bpy.data.collections["Crowd"].objects if o.type == 'MESH']) == 3
assert scene.frame_end - scene.frame_start + 1 == 6 * 24 + 1  # 6 s at the scene's 24 fps
assert stored() is not None and stored("plan_uid") == stored()
counts = {k: len(getattr(bpy.data, k)) for k in ("objects", "armatures", "actions", "meshes")}
assert bpy.ops.crowd.animate() == {'FINISHED'}  # again: replaces, never piles up
assert {k: len(getattr(bpy.data, k)) for k in counts} == counts

# The rig follows the engine's motion.
res = CrowdResult.load(stored())
scene.frame_set(scene.frame_start + 30)
rig = bpy.data.objects[f"{a.name} rig"]
i = res.agent_ids.index(a.name)
pelvis = np.array(rig.matrix_world @ rig.pose.bones["pelvis"].head)
assert np.allclose(pelvis, res.motion["root_positions"][i, 30], atol=1e-3), (pelvis, res.motion["root_positions"][i, 30])

out = Path("crowd.usdc").resolve()
assert bpy.ops.crowd.export_usd(filepath=str(out)) == {'FINISHED'} and out.is_file()
out_b = Path("blender.usdc").resolve()
assert bpy.ops.crowd.export_usd(filepath=str(out_b), method='BLENDER') == {'FINISHED'} and out_b.is_file()

# Apply a result made elsewhere (no bake data in it: the worker adds it).
plain = Path("plain.npz").resolve()
CrowdResult(agent_ids=res.agent_ids, plan_dt=res.plan_dt, plan_positions=res.plan_positions,
            plan_headings=res.plan_headings, motion=res.motion).save(plain)
assert bpy.ops.crowd.clear() == {'FINISHED'}
assert not any(o.trace_pace.role in ('PLAN', 'BAKED') for o in bpy.data.objects)
assert len(bpy.data.armatures) == 0 and len(bpy.data.actions) == 0
assert bpy.ops.crowd.apply_result(filepath=str(plain)) == {'FINISHED'}
assert len([o for o in bpy.data.objects if o.type == 'ARMATURE']) == 3 and len(plan_objects()) == 3

# A result kept from before version 3 (its bodies as extras `bake_*`) bakes the same rigs and bodies, with no
# worker run to prepare it (apply_result refuses a result without bodies).
from bl_ext.user_default.trace_pace.operators import apply_result
assert res.bodies is not None and res.bodies.has_mesh
with np.load(res.save(Path("v3.npz").resolve())) as z:
    arrays = dict(z)
old_names = {"rest_joints": "bake_rest_joints", "vertices": "bake_body_vertices", "faces": "bake_body_faces",
             "joint_indices": "bake_body_joint_indices", "joint_weights": "bake_body_joint_weights"}
for key, name in old_names.items():
    arrays[f"extra_{name}"] = arrays.pop(f"bodies_{key}")
arrays["version"] = np.int64(2)
np.savez_compressed("v2.npz", **arrays)
apply_result.apply_result(bpy.context, str(Path("v2.npz").resolve()))
body = bpy.data.objects[f"{a.name} body"]
assert np.allclose(np.array([v.co for v in body.data.vertices]), res.bodies.vertices[i], atol=1e-6)
scene.frame_set(scene.frame_start + 30)
rig = bpy.data.objects[f"{a.name} rig"]
assert np.allclose(np.array(rig.matrix_world @ rig.pose.bones["pelvis"].head), pelvis, atol=1e-6)
print("OK")
''', tmp_path, timeout=180)
    from pxr import Usd, UsdSkel
    for name, n in (("crowd.usdc", 3), ("blender.usdc", 3)):
        stage = Usd.Stage.Open(str(tmp_path / name))
        assert len([p for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton)]) == n, name
        lights = [p.GetPath() for p in stage.Traverse() if "Light" in p.GetTypeName()]
        assert not lights, (name, lights)  # the crowd only: not the world's dome light


def test_outside_files_preference_reaches_the_worker(tmp_path):
    """Issue 14: only the artist's explicit choice (a preference) lets the engine read files outside a scene's folder."""
    run_bpy(BUILD + '''
from bl_ext.user_default.trace_pace.operators import jobs
agent(-3.0, 0.0, goal=(3.0, 0.0))


def worker_args():
    job = jobs._EngineJob(bpy.context, False)
    try:
        job.worker.wait()
        assert job.worker.error is None, job.worker.error
        return job.worker.process.args
    finally:
        job.discard()


assert not prefs.allow_outside_files and "--allow-outside-files" not in worker_args()
prefs.allow_outside_files = True
assert "--allow-outside-files" in worker_args()
print("OK")
''', tmp_path)
