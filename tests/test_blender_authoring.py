"""Authoring operators and reading the scene for the engine, with bpy 5.0.1."""
from blender_session import run_bpy


def test_agents_waypoints_groups_and_list_selection(tmp_path):
    run_bpy('''
import math
from mathutils import Euler
scene = bpy.context.scene
settings = scene.trace_pace

# Add at the 3D cursor, heading from the cursor's rotation.
scene.cursor.location = (1.0, 2.0, 0.0)
scene.cursor.rotation_euler = Euler((0.0, 0.0, math.radians(90)))
assert bpy.ops.crowd.add_agent() == {'FINISHED'}
a = bpy.context.active_object
assert a.trace_pace.role == 'AGENT' and tuple(a.location) == (1.0, 2.0, 0.0)
from bl_ext.user_default.trace_pace.operators import scene_from_blender, crowd_objects
assert abs(scene_from_blender.heading_of(a) - math.pi / 2) < 1e-6
scene.cursor.rotation_euler = Euler((0.0, 0.0, 0.0))
scene.cursor.location = (-3.0, 0.0, 0.0)
bpy.ops.crowd.add_agent()
b = bpy.context.active_object

# List <-> viewport selection.
settings.agent_index = scene.objects.find(a.name)
assert bpy.context.active_object == a and a.select_get() and not b.select_get()
bpy.context.view_layer.objects.active = b
bpy.context.view_layer.update()  # runs the depsgraph handler
assert settings.agent_index == scene.objects.find(b.name)

# Waypoints: add (at the cursor, in order), reorder, time, remove.
bpy.context.view_layer.objects.active = a
for x in (5.0, 6.0, 7.0):
    scene.cursor.location = (x, 0.0, 0.0)
    assert bpy.ops.crowd.add_waypoint() == {'FINISHED'}
route = crowd_objects.waypoints_of(a, scene)
assert [w.location.x for w in route] == [5.0, 6.0, 7.0] and all(w.trace_pace.agent == a for w in route)
bpy.context.view_layer.objects.active = route[2]
bpy.ops.crowd.move_waypoint(direction='UP')
assert [w.location.x for w in crowd_objects.waypoints_of(a, scene)] == [5.0, 7.0, 6.0]
route = crowd_objects.waypoints_of(a, scene)
route[0].trace_pace.use_time, route[0].trace_pace.time = True, 3.0
bpy.context.view_layer.objects.active = route[1]
bpy.ops.crowd.remove_waypoint()
route = crowd_objects.waypoints_of(a, scene)
assert [w.location.x for w in route] == [5.0, 6.0] and [w.trace_pace.order for w in route] == [0, 1]
route[1].location.y = 1.5  # artists drag waypoints; the scene reads where they are now
bpy.context.view_layer.objects.active = None
expect_error(bpy.ops.crowd.add_waypoint, "agent active")

# Groups: need two agents; dissolve; select members.
for ob in bpy.context.selected_objects:
    ob.select_set(False)
a.select_set(True)
bpy.context.view_layer.objects.active = a
expect_error(bpy.ops.crowd.make_group, "two or more")
b.select_set(True)
assert bpy.ops.crowd.make_group() == {'FINISHED'}
assert a.trace_pace.group == b.trace_pace.group == "Group 1"
a.select_set(False); b.select_set(False)
bpy.context.view_layer.objects.active = a
bpy.ops.crowd.select_group()
assert set(bpy.context.selected_objects) == {a, b}

# The scene as the engine reads it.
import tempfile
data, names = scene_from_blender.read_scene(bpy.context, Path(tempfile.mkdtemp()))
ids = [ag["id"] for ag in data["agents"]]
ia = ids.index(a.name)
assert data["agents"][ia]["position"] == [1.0, 2.0]
assert [w["position"] for w in data["agents"][ia]["waypoints"]] == [[5.0, 0.0], [6.0, 1.5]]
assert data["agents"][ia]["waypoints"][0]["time"] == 3.0 and data["agents"][ia]["waypoints"][1]["time"] is None
assert sorted(data["groups"][0]) == sorted([a.name, b.name])
assert names[f"agents[{ia}].waypoints[1]"] == route[1].name
# guidance weights mean one thing (issue 11): as for 100 denoising steps in the panel, the scene file and
# the defaults; the scene carries the panel's values and the engine scales them, once, for the steps
from bl_ext.user_default.trace_pace.trace_pace_addon.trace.weights import DEFAULT_WEIGHTS, weights_for
settings.steps, settings.weight_obstacle = 10, 10.0
data, _ = scene_from_blender.read_scene(bpy.context, Path(tempfile.mkdtemp()))
assert data["guidance"]["weights"]["obstacle_avoidance"] == 10.0 == DEFAULT_WEIGHTS["obstacle_avoidance"]
assert data["guidance"]["weights"]["waypoint"] == settings.weight_waypoint
assert weights_for(10, data["guidance"]["weights"]) == weights_for(10) and weights_for(10)["obstacle_avoidance"] == 100.0

bpy.ops.crowd.dissolve_group()
assert a.trace_pace.group == b.trace_pace.group == ""
expect_error(bpy.ops.crowd.dissolve_group, "in a group")

# A group of one is reported naming the agent.
a.trace_pace.group = "Lonely"
try:
    scene_from_blender.read_scene(bpy.context, Path(tempfile.mkdtemp()))
    raise AssertionError("group of one accepted")
except scene_from_blender.BlenderSceneError as e:
    assert a.name in str(e) and "Lonely" in str(e)
a.trace_pace.group = ""

# Obstacles (footprint hull + height), walkable area (faces from above), terrain (mesh file).
bpy.ops.mesh.primitive_cube_add(size=2.0, location=(0.0, 5.0, 1.0))
cube = bpy.context.active_object
obstacles = bpy.data.collections.new("Obstacles")
scene.collection.children.link(obstacles)
obstacles.objects.link(cube)
settings.obstacles = obstacles
bpy.ops.mesh.primitive_plane_add(size=40.0, location=(0.0, 0.0, 0.0))
ground = bpy.context.active_object
settings.walkable = ground
settings.terrain = ground
folder = Path(tempfile.mkdtemp())
data, names = scene_from_blender.read_scene(bpy.context, folder)
hull = np.array(data["obstacles"][0]["polygon"])
assert len(hull) == 4 and np.allclose(np.sort(hull[:, 0]), [-1, -1, 1, 1]) and np.allclose(np.sort(hull[:, 1]), [4, 4, 6, 6])
assert abs(data["obstacles"][0]["height"] - 2.0) < 1e-6 and names["obstacles[0]"] == cube.name
# Engine messages about obstacles / waypoints are reported with the Blender object's name.
msg = scene_from_blender.name_the_object("obstacles[0].polygon: degenerate polygon (zero area)", names)
assert msg.startswith(f"Obstacle '{cube.name}': obstacles[0]")
msg = scene_from_blender.name_the_object(f"agents[{ia}] (id '{a.name}').waypoints[1].position: inside an obstacle", names)
assert msg.startswith(f"Waypoint '{route[1].name}': ")
assert scene_from_blender.name_the_object("duration: bad", names) == "duration: bad"
assert len(data["walkable"]) == 2  # two triangles of the plane
assert (folder / data["terrain"]["mesh"]).read_text().count("\\nf ") == 2

# Off the terrain: an agent's waypoint beyond the ground plane.
route[1].location = (100.0, 0.0, 0.0)
try:
    scene_from_blender.read_scene(bpy.context, folder)
    raise AssertionError("waypoint off the terrain accepted")
except scene_from_blender.BlenderSceneError as e:
    assert route[1].name in str(e) and "off the terrain" in str(e)

# Scatter over the selected surface: count, on the surface, spaced, clear of the obstacle.
route[1].location = (6.0, 1.5, 0.0)
settings.scatter_count = 25
for ob in bpy.context.selected_objects:
    ob.select_set(False)
bpy.context.view_layer.objects.active = ground
assert bpy.ops.crowd.scatter_agents() == {'FINISHED'}
agents = crowd_objects.agents(scene)
assert len(agents) == 27
xy = np.array([ag.location[:2] for ag in agents])
d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(xy)) * 99
assert d.min() >= 0.6 and np.abs(xy).max() <= 20, (d.min(), np.abs(xy).max())
assert not any(abs(x) < 1 and 4 < y < 6 for x, y in xy)
# The redo panel's options: count, seed, radius (spacing) and one heading for all.
bpy.ops.object.select_all(action='DESELECT')
bpy.context.view_layer.objects.active = ground
assert bpy.ops.crowd.scatter_agents(count=6, seed=3, radius=0.6, heading_mode='DIRECTION', direction=1.0) == {'FINISHED'}
new = [ag for ag in crowd_objects.agents(scene) if ag not in agents]
assert len(new) == 6 and settings.scatter_count == 6
assert all(abs(ag.trace_pace.radius - 0.6) < 1e-6 and abs(ag.rotation_euler.z - 1.0) < 1e-6 for ag in new)
xy_new = np.array([ag.location[:2] for ag in new])
d = np.linalg.norm(xy_new[:, None] - xy_new[None], axis=-1) + np.eye(6) * 99
assert d.min() >= 1.2 + settings.social_distance - 1e-6, d.min()
bpy.data.batch_remove(new)
bpy.context.view_layer.objects.active = ground
assert bpy.ops.crowd.scatter_agents(count=6, seed=3, radius=0.6) == {'FINISHED'}  # same seed, same places
again = [ag for ag in crowd_objects.agents(scene) if ag not in agents]
assert np.allclose(np.array([ag.location[:2] for ag in again]), xy_new)
assert len({round(ag.rotation_euler.z, 4) for ag in again}) == 6  # random headings
bpy.context.view_layer.objects.active = cube
bpy.ops.object.select_all(action='DESELECT')
bpy.context.view_layer.objects.active = scene.objects["Light"]
expect_error(bpy.ops.crowd.scatter_agents, "Select a mesh")
print("OK")
''', tmp_path)


def test_panels_and_lists_draw_existing_properties_and_operators(tmp_path):
    """Background Blender draws no UI, so draw each panel into a recording layout that checks every name."""
    run_bpy('''
from bl_ext.user_default.trace_pace.panels import sidebar, lists, preferences
import types

class Layout:
    def __init__(self, log): self.log = log; self.active = True
    def _child(self, *a, **k): return Layout(self.log)
    row = column = box = split = _child
    def label(self, **k): self.log.append(("label", k.get("text")))
    def progress(self, **k): self.log.append(("progress", k))
    def prop(self, data, name, **k):
        assert name in data.bl_rna.properties, name
        self.log.append(("prop", name))
    def operator(self, idname, **k):
        cat, name = idname.split(".")
        assert hasattr(bpy.types, f"{cat.upper()}_OT_{name}"), idname
        self.log.append(("operator", idname))
        return types.SimpleNamespace()
    def template_list(self, listtype, listid, data, prop, active_data, active_prop, **k):
        assert hasattr(bpy.types, listtype) and prop in data.bl_rna.properties
        assert active_prop in active_data.bl_rna.properties, active_prop
        self.log.append(("list", listtype))

scene = bpy.context.scene
bpy.ops.crowd.add_agent(); a = bpy.context.active_object
a.trace_pace.group = "g"
bpy.ops.crowd.add_agent(); b = bpy.context.active_object
b.trace_pace.group = "g"
bpy.ops.crowd.add_waypoint()
wp = bpy.context.active_object
wp.trace_pace.use_time = True
bpy.context.window_manager.trace_pace_job.running = True
log = []
for panel in sidebar.CLASSES:
    for active in (b, wp):
        bpy.context.view_layer.objects.active = active
        panel.draw(types.SimpleNamespace(layout=Layout(log)), bpy.context)
ops = {x[1] for x in log if x[0] == "operator"}
assert {"crowd.plan", "crowd.animate", "crowd.export_usd", "crowd.add_agent", "crowd.scatter_agents",
        "crowd.add_waypoint", "crowd.remove_waypoint", "crowd.move_waypoint", "crowd.make_group",
        "crowd.dissolve_group", "crowd.select_group", "crowd.apply_result", "crowd.clear"} <= ops
assert ("prop", "time") in log and any(x[0] == "progress" for x in log)

# An out-of-date bake: the main panel says so and offers both ways out.
bpy.context.window_manager.trace_pace_job.running = False
scene.trace_pace.bake_state = 'STALE'
stale_log = []
sidebar.CROWD_PT_main.draw(types.SimpleNamespace(layout=Layout(stale_log)), bpy.context)
assert ("label", "Baked crowd is out of date") in stale_log
# (Animate, Animate Selected, Animate Changed, Animate Again)
assert stale_log.count(("operator", "crowd.animate")) == 4 and stale_log.count(("operator", "crowd.clear")) == 2
scene.trace_pace.bake_state = 'NONE'
bpy.context.window_manager.trace_pace_job.running = True

# File > Export > Crowd (USD), and the FileHandler that offers it as a collection exporter.
from bl_ext.user_default.trace_pace.operators import result_io
menu = bpy.types.TOPBAR_MT_file_export
assert result_io.menu_export in menu._dyn_ui_initialize()
menu_log = []
result_io.menu_export(types.SimpleNamespace(layout=Layout(menu_log)), bpy.context)
assert menu_log == [("operator", "crowd.export_usd")]
fh = bpy.types.FileHandler.bl_rna_get_subclass_py("CROWD_FH_usd")
assert fh.bl_export_operator == "crowd.export_usd" and ".usdc" in fh.bl_file_extensions.split(";")
assert ("label", f"g: {a.name}, {b.name}") in log
prefs = bpy.context.preferences.addons["bl_ext.user_default.trace_pace"].preferences
preferences.CROWD_AddonPreferences.draw(types.SimpleNamespace(layout=Layout(log), bl_rna=prefs.bl_rna), bpy.context)
assert ("operator", "crowd.check_engine") in log and ("prop", "python_path") in log

ui_list = types.SimpleNamespace(bitflag_filter_item=1 << 30)  # what Blender gives a UIList instance
# The lists filter to agents / the active agent's waypoints, in route order.
flags, order = lists.CROWD_UL_agents.filter_items(ui_list, bpy.context, scene, "objects")
shown = [ob.name for ob, f in zip(scene.objects, flags) if f]
assert sorted(shown) == sorted([a.name, b.name])
bpy.context.view_layer.objects.active = b
scene.cursor.location = (3, 0, 0)
bpy.ops.crowd.add_waypoint()
flags, order = lists.CROWD_UL_waypoints.filter_items(ui_list, bpy.context, scene, "objects")
shown = sorted((order[i], ob.name) for i, (ob, f) in enumerate(zip(scene.objects, flags)) if f)
assert [n for _, n in shown] == [wp.name, bpy.context.active_object.name]
print("OK")
''', tmp_path)
