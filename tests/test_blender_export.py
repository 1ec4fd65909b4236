"""Issue 13: results belong to the .blend, plan / animate state, export from what the scene holds, clean
deletion, plan reuse. Driven as an artist would with bpy 5.0.1 (background mode); USD read back with pxr."""
import numpy as np
from pxr import Tf, Usd, UsdSkel

from blender_session import run_bpy

CROWD = '''
import glob, shutil, tempfile
from bl_ext.user_default.trace_pace.operators import crowd_objects
from bl_ext.user_default.trace_pace.trace_pace_addon.result import CrowdResult
scene = bpy.context.scene
settings = scene.trace_pace


def crowd(n, duration=2.0):
    """n agents walking east in a row on a ground plane, in the current (fresh) file."""
    if "Cube" in bpy.data.objects:
        bpy.data.objects.remove(bpy.data.objects["Cube"])
    s = bpy.context.scene.trace_pace
    s.duration = duration
    bpy.ops.mesh.primitive_plane_add(size=40.0, location=(0.0, 0.0, 0.0))
    s.terrain = bpy.context.active_object
    return [agent(-4.0, -4.0 + 1.5 * i, goal=(4.0, -4.0 + 1.5 * i)) for i in range(n)]


def export(name, **kw):
    out = Path(name).resolve()
    assert bpy.ops.crowd.export_usd(filepath=str(out), **kw) == {'FINISHED'}
    return out
'''


def _skeletons(path):
    stage = Usd.Stage.Open(str(path))
    return stage, {p.GetParent().GetName(): UsdSkel.Skeleton(p) for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton)}


def _animation(stage, skel):
    """{time code: (translations (24, 3), rotations wxyz (24, 4))} of a skeleton's bound animation."""
    anim = UsdSkel.Animation(stage.GetPrimAtPath(UsdSkel.BindingAPI(skel.GetPrim()).GetAnimationSourceRel().GetTargets()[0]))
    out = {}
    for t in anim.GetTranslationsAttr().GetTimeSamples():
        tr = np.array(anim.GetTranslationsAttr().Get(t))
        rot = np.array([[q.GetReal(), *q.GetImaginary()] for q in anim.GetRotationsAttr().Get(t)])
        out[t] = (tr, rot)
    return out


def test_two_shots_named_alike_each_export_their_own_crowd(tmp_path):
    """The issue's scenario: shot files of the same name in two folders, one with 5 agents, one with 2; each
    reopened file exports its own crowd, also after the temporary folder is emptied, and after Save As."""
    run_bpy(CROWD + '''
tmp = Path(tempfile.gettempdir())
for folder in ("seqA", "seqB", "elsewhere"):
    Path(folder).mkdir()
crowd(5)
assert bpy.ops.crowd.animate() == {'FINISHED'}
bpy.ops.wm.save_as_mainfile(filepath=str(Path("seqA/shot.blend").resolve()))
uid_a = settings.result_uid
assert Path(f"seqA/shot.crowd/{uid_a}.npz").is_file()

bpy.ops.wm.read_homefile(use_empty=False)
crowd(2)
assert bpy.ops.crowd.animate() == {'FINISHED'}
bpy.ops.wm.save_as_mainfile(filepath=str(Path("seqB/shot.blend").resolve()))
assert Path(f"seqB/shot.crowd/{bpy.context.scene.trace_pace.result_uid}.npz").is_file()
assert bpy.context.scene.trace_pace.result_uid != uid_a

# Nothing of either shot is left in a shared temporary folder: emptying it changes nothing.
for p in glob.glob(str(tmp / "trace_pace_*")):
    shutil.rmtree(p, ignore_errors=True)

bpy.ops.wm.open_mainfile(filepath=str(Path("seqA/shot.blend").resolve()))
assert bpy.context.scene.trace_pace.bake_state == 'CURRENT'
export("a.usdc")
bpy.ops.wm.open_mainfile(filepath=str(Path("seqB/shot.blend").resolve()))
export("b.usdc")

# Save As copies the results beside the new file; the copy works without the first folder.
bpy.ops.wm.open_mainfile(filepath=str(Path("seqA/shot.blend").resolve()))
bpy.ops.wm.save_as_mainfile(filepath=str(Path("elsewhere/take2.blend").resolve()))
assert Path(f"elsewhere/take2.crowd/{uid_a}.npz").is_file()
shutil.rmtree("seqA/shot.crowd")
bpy.ops.wm.open_mainfile(filepath=str(Path("elsewhere/take2.blend").resolve()))
export("a2.usdc")
print("OK")
''', tmp_path, timeout=240, env={"TMPDIR": str(tmp_path)})
    counts = {name: len(_skeletons(tmp_path / name)[1]) for name in ("a.usdc", "b.usdc", "a2.usdc")}
    assert counts == {"a.usdc": 5, "b.usdc": 2, "a2.usdc": 5}, counts


def test_plan_after_animate_marks_the_bake_stale_and_export_says_so(tmp_path):
    out = run_bpy(CROWD + '''
a, b = crowd(2)
assert bpy.ops.crowd.animate() == {'FINISHED'}
assert settings.bake_state == 'CURRENT'
crowd_objects.waypoints_of(a, scene)[0].location = (4.0, 3.0, 0.0)
assert bpy.ops.crowd.plan() == {'FINISHED'}
assert settings.bake_state == 'STALE' and len(bpy.data.armatures) == 2  # kept, marked
msg = expect_error(bpy.ops.crowd.export_usd, "out of date", "Plan ran after Animate", "Press Animate",
                   filepath=str(Path("stale.usdc").resolve()))
assert "--" not in msg and "kinematic" not in msg, msg
assert not Path("stale.usdc").exists()
expect_error(bpy.ops.crowd.export_usd, "out of date", filepath=str(Path("stale.usdc").resolve()), method='BLENDER')
export("stale.usdc", include_stale=True)  # the artist's explicit choice

# Or the artist removes the old rigs with the plan.
assert bpy.ops.crowd.plan(baked_crowd='REMOVE') == {'FINISHED'}
assert settings.bake_state == 'NONE' and len(bpy.data.armatures) == 0 and len(bpy.data.actions) == 0
assert not any(o.trace_pace.role == 'BAKED' for o in bpy.data.objects)
expect_error(bpy.ops.crowd.export_usd, "no baked crowd", filepath=str(Path("none.usdc").resolve()))

# Animate follows the current plan without planning again; then the bake is current and exports.
assert bpy.ops.crowd.animate() == {'FINISHED'}
assert settings.bake_state == 'CURRENT'
export("fresh.usdc")
plan = CrowdResult.load(stored("plan_uid"))
baked = CrowdResult.load(stored())
assert np.allclose(plan.plan_positions, baked.plan_positions)
print("OK")
''', tmp_path, timeout=180)
    # Plan, Plan again, Animate: the last Animate reused the plan; Animate after an edit + Plan did too.
    assert out.count("(the current plan, not planned again)") == 1, out[-3000:]
    assert "Animate   0% animating the current plan" in out
    assert len(_skeletons(tmp_path / "fresh.usdc")[1]) == 2


def test_animate_plans_again_only_when_the_plan_is_out_of_date(tmp_path):
    out = run_bpy(CROWD + '''
a, b = crowd(2)
assert bpy.ops.crowd.plan() == {'FINISHED'}
print("-- animate 1")
assert bpy.ops.crowd.animate() == {'FINISHED'}   # reuses the plan
a.trace_pace.speed = 0.8
print("-- animate 2")
assert bpy.ops.crowd.animate() == {'FINISHED'}   # the scene changed: plans again
print("END")
''', tmp_path, timeout=180)
    first, second = out.split("-- animate 1")[1].split("-- animate 2")
    # (progress lines are throttled by time, so the planner's own messages may or may not be printed: the
    # operator's report says whether the plan was reused)
    assert "(the current plan, not planned again)" in first, first
    assert "(the current plan, not planned again)" not in second and "Animate: 2 agents" in second, second


def test_export_follows_the_scene_edits_frames_and_fps(tmp_path):
    out = run_bpy(CROWD + '''
scene.render.fps, scene.render.fps_base = 30, 1.0
scene.frame_start = 1001
a, b, c = crowd(3, duration=2.0)
assert bpy.ops.crowd.animate() == {'FINISHED'}
assert (scene.frame_start, scene.frame_end) == (1001, 1001 + 60)
res = CrowdResult.load(stored())
np.save("engine_root.npy", res.motion["root_positions"])
print("IDS", ",".join(res.agent_ids))

export("fast.usdc")
export("sampled.usdc", source='SCENE')

# A hand edit: agent a's pelvis 1 m up on frame 1031, keyed as an artist would.
rig_a = bpy.data.objects[f"{a.name} rig"]
scene.frame_set(1031)
pb = rig_a.pose.bones["pelvis"]
pb.location[1] += 1.0  # the pelvis bone's Y axis is world up
pb.keyframe_insert("location", frame=1031)
# Rename b's rig; delete c's rig (its body, armature and action go with it).
rig_b = bpy.data.objects[f"{b.name} rig"]
rig_b.name = "Hero rig"
rig_c = bpy.data.objects[f"{c.name} rig"]
names_c = (rig_c.data.name, rig_c.animation_data.action.name)
for o in bpy.context.selected_objects:
    o.select_set(False)
rig_c.select_set(True)
bpy.context.view_layer.objects.active = rig_c
assert bpy.ops.object.delete() == {'FINISHED'}
bpy.context.view_layer.update()
assert f"{c.name} body" not in bpy.data.objects and f"{c.name} body" not in bpy.data.meshes
assert names_c[0] not in bpy.data.armatures and names_c[1] not in bpy.data.actions
assert len(bpy.data.armatures) == 2 and len(bpy.data.actions) == 2
assert len([o for o in bpy.data.objects if o.trace_pace.role == 'BAKED']) == 4
export("edited.usdc")

# Moving a whole rig (no depsgraph update in between) is an edit too: exported where it is.
rig_b.location.x += 2.0
export("moved.usdc")
rig_b.location.x -= 2.0

# Deleting an agent takes its waypoints along.
wp = crowd_objects.waypoints_of(a, scene)[0].name
bpy.data.objects.remove(a)
bpy.context.view_layer.update()
assert wp not in bpy.data.objects
print("OK")
''', tmp_path, timeout=240)
    assert "(from the baked result)" in out.split("fast.usdc")[1].split("\n")[0], out[-2000:]
    assert "(sampled from the scene)" in out.split("sampled.usdc")[1].split("\n")[0]
    assert "(sampled from the scene)" in out.split("edited.usdc")[1].split("\n")[0]
    ids = [Tf.MakeValidIdentifier(i) for i in out.split("IDS ")[1].split("\n")[0].split(",")]
    engine_root = np.load(tmp_path / "engine_root.npy")

    fast_stage, fast = _skeletons(tmp_path / "fast.usdc")
    scene_stage, sampled = _skeletons(tmp_path / "sampled.usdc")
    assert sorted(fast) == sorted(sampled) == sorted(ids)
    for stage in (fast_stage, scene_stage):
        assert stage.GetTimeCodesPerSecond() == 30 and stage.GetFramesPerSecond() == 30
        assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (1001, 1061)
    for name in ids:
        fa, sa = _animation(fast_stage, fast[name]), _animation(scene_stage, sampled[name])
        assert sorted(fa) == sorted(sa) == list(range(1001, 1062)), (sorted(fa)[:3], sorted(sa)[:3])
        for t in fa:
            assert np.allclose(fa[t][0], sa[t][0], atol=1e-4), (name, t)
            assert np.allclose(np.abs(np.sum(fa[t][1] * sa[t][1], axis=1)), 1.0, atol=1e-4), (name, t)
        # Frame 1001 is the engine's frame 0 (same rate: no resampling), 1031 its frame 30.
        i = ids.index(name)
        assert np.allclose(fa[1001][0][0], engine_root[i, 0], atol=1e-4)
        assert np.allclose(sa[1031][0][0], engine_root[i, 30], atol=1e-4)

    edited_stage, edited = _skeletons(tmp_path / "edited.usdc")
    a, b, c = ids
    assert sorted(edited) == sorted([a, "Hero"]), sorted(edited)  # renamed and deleted rigs honoured
    ea, fa = _animation(edited_stage, edited[a]), _animation(fast_stage, fast[a])
    assert np.allclose(ea[1031][0][0], fa[1031][0][0] + [0.0, 0.0, 1.0], atol=1e-4)
    assert np.allclose(ea[1001][0], fa[1001][0], atol=1e-4) and np.allclose(ea[1045][0], fa[1045][0], atol=1e-4)
    eb, fb = _animation(edited_stage, edited["Hero"]), _animation(fast_stage, fast[b])
    assert all(np.allclose(eb[t][0], fb[t][0], atol=1e-4) for t in fb)
    moved_stage, moved = _skeletons(tmp_path / "moved.usdc")
    mb = _animation(moved_stage, moved["Hero"])
    assert all(np.allclose(mb[t][0][0], fb[t][0][0] + [2.0, 0.0, 0.0], atol=1e-4) for t in fb)
