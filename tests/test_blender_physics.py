"""Animate with Motion = Physics (PACER humanoids in MuJoCo) from Blender, with bpy 5.0.1: the synchronous
background path bakes every agent and shows the engine's physics outcome; the modal path reports the
physics stage's progress and ESC stops it; a missing policy file is named and changes nothing.

The policy is the bundled one, assets/pace/tracker.pt (the add-on's default).
"""
from blender_session import run_bpy
from test_blender_modal import STAND_INS

LAYOUT = '''
from types import SimpleNamespace
from bl_ext.user_default.trace_pace.operators import crowd_objects, jobs, physics_outcome, action_shim
from bl_ext.user_default.trace_pace.panels import lists, sidebar
from bl_ext.user_default.trace_pace.trace_pace_addon.result import CrowdResult

ICONS = set(bpy.types.UILayout.bl_rna.functions["label"].parameters["icon"].enum_items.keys())


class Layout:
    """Records what a panel's draw() puts in it: ("label", text, icon), ("prop", name), ("operator", id), ("box",)."""
    def __init__(self, log):
        self.log, self.active, self.enabled = log, True, True

    def row(self, **kw):
        return Layout(self.log)

    column = row

    def box(self):
        self.log.append(("box",))
        return Layout(self.log)

    def label(self, text="", icon='NONE'):
        assert icon in ICONS, icon
        self.log.append(("label", text, icon))

    def prop(self, data, name, **kw):
        assert hasattr(data, name), name
        self.log.append(("prop", name))

    def operator(self, idname, **kw):
        self.log.append(("operator", idname))
        return SimpleNamespace()

    def template_list(self, *args, **kw):
        self.log.append(("list",))

    def progress(self, **kw):
        self.log.append(("progress", kw.get("text")))


def draw(panel_class):
    log = []
    panel_class.draw(SimpleNamespace(layout=Layout(log)), bpy.context)
    return log


def labels(log):
    return [entry[1] for entry in log if entry[0] == "label"]


def list_row(ob):
    log = []
    lists.CROWD_UL_agents.draw_item(None, bpy.context, Layout(log), scene, ob, 0, settings, "agent_index", 0)
    return labels(log)


def make_active(ob):
    for other in bpy.context.selected_objects:
        other.select_set(False)
    ob.select_set(True)
    bpy.context.view_layer.objects.active = ob
'''


def test_background_physics_animate_bakes_every_agent_and_shows_the_outcome(tmp_path):
    run_bpy(LAYOUT + '''
scene = bpy.context.scene
settings = scene.trace_pace
bpy.data.objects.remove(bpy.data.objects["Cube"])
prefs = bpy.context.preferences.addons["bl_ext.user_default.trace_pace"].preferences
assert {i.identifier for i in settings.bl_rna.properties["motion"].enum_items} == {"kinematic", "physics"}
assert ("prop", "motion") in draw(sidebar.CROWD_PT_main)  # the choice sits next to Animate
assert ("prop", "physics_clearance") in draw(sidebar.CROWD_PT_settings)

a = agent(-2.0, 0.0, goal=(2.0, 0.0))
b = agent(2.0, 1.0, heading=3.14, goal=(-2.0, 1.0))
c = agent(0.0, -2.5, heading=1.57, goal=(0.0, 2.5))
agents = (a, b, c)
settings.duration = 3.0
bpy.ops.mesh.primitive_plane_add(size=12.0, location=(0.0, 0.0, 0.0))
settings.terrain = bpy.context.active_object

# A missing policy file is named, and nothing runs or changes.
settings.motion = 'physics'
before = snapshot()
prefs.pace_policy = "/nonexistent/tracker.pt"
expect_error(bpy.ops.crowd.animate, "/nonexistent/tracker.pt", "does not exist")
prefs.pace_policy = ""
bundled = jobs.BUNDLED_POLICY
jobs.BUNDLED_POLICY = Path("/nonexistent/assets/pace/tracker.pt")
expect_error(bpy.ops.crowd.animate, "Physics policy file missing", "/nonexistent/assets/pace/tracker.pt",
             "Kinematic")
jobs.BUNDLED_POLICY = bundled
assert bundled.is_file(), f"the bundled physics policy {bundled} is missing"
assert snapshot() == before and settings.physics_status == ""

# Animate with physics, synchronously (background mode).
assert bpy.ops.crowd.animate() == {'FINISHED'}
res = CrowdResult.load(stored())
x = res.extras
assert x["physics_fell"].shape == (3,) and x["physics_assist_force_mean"].shape == (3,), sorted(x)
from bl_ext.user_default.trace_pace.trace_pace_addon.pace.follow import EVENT_KINDS
assert [str(k) for k in x["physics_event_kinds"]] == list(EVENT_KINDS)
assert physics_outcome.ENGINE_EVENT_KINDS == EVENT_KINDS

# Every agent baked: a rig with keys on all 99 channels over the whole range, and a body.
frames = 3 * 24 + 1
assert scene.frame_end - scene.frame_start + 1 == frames
crowd = bpy.data.collections["Crowd"].objects
for ob in agents:
    rig = bpy.data.objects[f"{ob.name} rig"]
    assert rig.name in crowd and rig.type == 'ARMATURE'
    curves = action_shim.object_fcurves(rig)
    assert len(curves) == 3 + 24 * 4, len(curves)
    assert all(len(fc.keyframe_points) == frames for fc in curves)
    assert any(o.parent == rig and o.type == 'MESH' for o in crowd)
# The rig moves as the physics simulation did (its own motion, not the kinematic reference's).
i = res.agent_ids.index(a.name)
rig = bpy.data.objects[f"{a.name} rig"]
for k in (0, 20, 60):
    scene.frame_set(scene.frame_start + k)
    f = k * res.motion["fps"] / 24.0
    assert abs(f - round(f)) < 1e-6
    pelvis = np.array(rig.matrix_world @ rig.pose.bones["pelvis"].head)
    assert np.allclose(pelvis, res.motion["root_positions"][i, int(round(f))], atol=1e-3), k

# The outcome is shown: the engine's summary as status, each agent's numbers on it and its baked objects.
summary = [str(s) for s in x["physics_summary"]]
assert settings.physics_status == summary[0] and summary[0].startswith("physics: ")
assert f"{int(x['physics_fell'].sum())} of 3 fell" in settings.physics_status
main = labels(draw(sidebar.CROWD_PT_main))
shown = " ".join(main)
assert "Physics: " in shown and "root assist mean" in shown.lower(), main
for ob in agents:
    j = res.agent_ids.index(ob.name)
    p = ob.trace_pace.physics
    assert p.valid and p.fell == bool(x["physics_fell"][j])
    assert abs(p.assist_mean - float(x["physics_assist_force_mean"][j])) < 1e-3
    assert abs(p.assist_max - float(x["physics_assist_force_max"][j])) < 1e-3
    assert abs(p.reference_error - float(x["physics_reference_error"][j])) < 1e-5
    mine = x["physics_event_agent"] == j
    kinds = x["physics_event_kind"][mine]
    assert p.obstacle_contacts == int(np.sum(kinds == EVENT_KINDS.index("hit_obstacle")))
    assert p.agent_contacts == int(np.sum(kinds == EVENT_KINDS.index("hit_agent")))
    falls = x["physics_event_time"][mine][kinds == EVENT_KINDS.index("fell")]
    if p.fell:
        assert abs(p.fell_time - float(falls[0])) < 1e-4
    assert p.lost == bool(x["physics_lost"][j])
    for baked in (bpy.data.objects[f"{ob.name} rig"], bpy.data.objects[f"{ob.name} body"]):
        assert baked.trace_pace.physics.valid and baked.trace_pace.physics.assist_mean == p.assist_mean

    make_active(ob)
    box = labels(draw(sidebar.CROWD_PT_agents))
    assert "Last physics run" in box, box
    assert f"Root assist: mean {p.assist_mean:.0f} N, max {p.assist_max:.0f} N" in box, box
    assert (f"Fell at {p.fell_time:.2f} s" in " ".join(box)) == p.fell, box
    assert ("Stayed on its feet" in box) == (not p.fell), box
    row = list_row(ob)
    assert row[-1] == (f"fell {p.fell_time:.1f} s" if p.fell else f"lost {p.lost_time:.1f} s" if p.lost else
                       f"{p.obstacle_contacts + p.agent_contacts} contacts"
                       if p.obstacle_contacts + p.agent_contacts else "ok"), row

# Saved in the .blend: the Motion choice and the outcome.
a_name = a.name  # the objects are new ones after the file is opened again
blend = str(Path("physics.blend").resolve())
bpy.ops.wm.save_as_mainfile(filepath=blend)
settings.motion = 'kinematic'
bpy.ops.wm.open_mainfile(filepath=blend)
scene = bpy.context.scene
settings = scene.trace_pace
assert settings.motion == 'physics' and settings.physics_status == summary[0]
assert all(bpy.data.objects[ob].trace_pace.physics.valid for ob in res.agent_ids)

# A kinematic Animate replaces the outcome: none shown any more.
settings.motion = 'kinematic'
assert bpy.ops.crowd.animate() == {'FINISHED'}
assert "physics_fell" not in CrowdResult.load(stored()).extras
assert settings.physics_status == ""
assert not any(o.trace_pace.physics.valid for o in bpy.data.objects)
assert not any("Physics" in t for t in labels(draw(sidebar.CROWD_PT_main)))
make_active(bpy.data.objects[a_name])
assert "Last physics run" not in labels(draw(sidebar.CROWD_PT_agents))
assert len(list_row(bpy.data.objects[a_name])) == 4  # name, speed, body, group: no outcome column

# Physics again, then Clear forgets it.
settings.motion = 'physics'
assert bpy.ops.crowd.animate() == {'FINISHED'} and settings.physics_status.startswith("physics: ")
status = settings.physics_status
assert bpy.ops.crowd.plan() == {'FINISHED'}  # the baked crowd stays, and so does its outcome
assert settings.physics_status == status and bpy.data.objects[a_name].trace_pace.physics.valid
assert bpy.ops.crowd.clear() == {'FINISHED'}
assert settings.physics_status == "" and not any(o.trace_pace.physics.valid for o in bpy.data.objects)
print("OK")
''', tmp_path, timeout=400)


def test_modal_physics_animate_reports_progress_and_esc_stops_it(tmp_path):
    (tmp_path / "tmp").mkdir()
    run_bpy(STAND_INS + '''
from bl_ext.user_default.trace_pace.trace_pace_addon.result import CrowdResult
settings.motion = 'physics'
bpy.ops.mesh.primitive_plane_add(size=60.0, location=(0.0, 0.0, 0.0))
settings.terrain = bpy.context.active_object
a = agent(-2.0, 0.0, goal=(2.0, 0.0))
b = agent(2.0, 1.0, heading=3.14, goal=(-2.0, 1.0))

# A short run to the end: the physics stage's progress shows, then the outcome is applied and reported.
settings.duration = 2.0
ctx = Context()
op = start(jobs.CROWD_OT_animate, ctx)
result, seen, _ = run_to_end(jobs.CROWD_OT_animate, op, ctx)
assert result == {'FINISHED'}, op.reports
check_closed(op, ctx)
assert any(m.startswith("following plan 1, 0.0 s: physics") for _, m, _ in seen), seen  # plan and stage named
fractions = [f for f, _, _ in seen]
assert fractions == sorted(fractions), fractions
assert "physics_fell" in CrowdResult.load(stored()).extras
assert settings.physics_status.startswith("physics: ")
assert op.reports == [({'INFO'}, f"Animate: 2 agents; {settings.physics_status}")], op.reports
rigs = sorted(o.name for o in bpy.data.collections["Crowd"].objects if o.type == 'ARMATURE')
assert rigs == [f"{a.name} rig", f"{b.name} rig"]

# A long run, cancelled with ESC while the humanoids are being simulated: the scene keeps the last result.
settings.duration = 120.0
for i in range(4):
    agent(-20.0 + 3.0 * i, -10.0, heading=1.57, goal=(-20.0 + 3.0 * i, 20.0))
ctx = Context()
before = scene_state()
status = settings.physics_status
op = start(jobs.CROWD_OT_animate, ctx)
t0 = time.time()
while ": physics " not in state.message:
    time.sleep(0.05)
    result, _ = timer_step(jobs.CROWD_OT_animate, op, ctx)
    assert result == {'RUNNING_MODAL'}, (result, op.reports)
    assert time.time() - t0 < 240.0, f"never reached the physics stage: {state.message}"
worker = op._job.worker
assert not worker.done, "the physics run finished before it could be cancelled"
assert ctx.workspace.texts[-1].startswith("Animate ") and "physics" in ctx.workspace.texts[-1]
t0 = time.time()
assert jobs.CROWD_OT_animate.modal(op, ctx, Event('ESC')) == {'CANCELLED'}, op.reports
assert time.time() - t0 < 15.0
assert worker.done and worker.cancelled and worker.result is None and worker.process.returncode == 2
assert op.reports == [({'WARNING'}, "Animate cancelled: the scene is unchanged")], op.reports
check_closed(op, ctx)
assert scene_state() == before and settings.physics_status == status
print("OK")
''', tmp_path, timeout=400, env={"TMPDIR": str(tmp_path / "tmp")})
