"""Iteration on a shot (issue 13): Re-plan / Animate Selected keep the other agents, their paths and their rigs;
driven as an artist would with bpy 5.0.1 (background mode)."""
import re

from blender_session import run_bpy

CROSSING = '''
import math
from bl_ext.user_default.trace_pace.operators import crowd_objects
from bl_ext.user_default.trace_pace.trace_pace_addon.result import CrowdResult
scene = bpy.context.scene
settings = scene.trace_pace
bpy.data.objects.remove(bpy.data.objects["Cube"])
settings.duration = 8.0
# a walks east through the origin, c parallel 3 m north; b starts south of the origin and turns east
a = agent(-4.0, 0.0, goal=(4.0, 0.0))
b = agent(0.0, -4.0, heading=math.pi / 2, goal=(4.0, -4.0))
c = agent(-4.0, 3.0, goal=(4.0, 3.0))


def select_only(*obs):
    for ob in scene.objects:
        ob.select_set(False)
    for ob in obs:
        ob.select_set(True)


def result(uid_prop="result_uid"):
    return CrowdResult.load(stored(uid_prop))
'''


def test_animate_selected_replans_one_agent_and_keeps_the_others_and_their_rigs(tmp_path):
    run_bpy(CROSSING + '''
assert bpy.ops.crowd.animate() == {'FINISHED'}
before = result()
rig_c = bpy.data.objects["Agent.002 rig"]
rig_c.location.x = 1.0   # a hand edit on a kept rig
(wp,) = crowd_objects.waypoints_of(b, scene)
wp.location = (0.0, 5.0, 0.0)            # b's waypoint moved north: b now crosses a's path at the origin
select_only(wp)                          # selecting the waypoint selects its agent
bpy.ops.crowd.animate(selected_only=True)
after = result()
assert after.agent_ids == before.agent_ids == ["Agent", "Agent.001", "Agent.002"]
for i in (0, 2):
    assert after.plan_positions[i].tobytes() == before.plan_positions[i].tobytes()
    assert after.motion["joint_quaternions"][i].tobytes() == before.motion["joint_quaternions"][i].tobytes()
assert np.linalg.norm(after.plan_positions[1, -1] - [0.0, 5.0]) < 0.3
assert np.linalg.norm(after.plan_positions[1] - after.plan_positions[0], axis=-1).min() >= 0.58
assert bpy.data.objects["Agent.002 rig"] == rig_c and rig_c.location.x == 1.0   # the kept rig, edit and all
rig_b = bpy.data.objects["Agent.001 rig"]
assert rig_b.animation_data.action.name == "Agent.001 motion"
assert [ob.name for ob in scene.objects if ob.trace_pace.role == 'BAKED'].count("Agent.001 body") == 1
assert not [m for m in bpy.data.meshes if m.users == 0 and m.name.startswith("Agent.001")]  # no orphans
assert settings.bake_state == 'CURRENT' and settings.bake_fingerprint == "edited by hand"
print("OK")
''', tmp_path, timeout=240)


def test_replan_selected_keeps_the_other_plans_and_names_what_is_missing(tmp_path):
    run_bpy(CROSSING + '''
select_only(b)
expect_error(bpy.ops.crowd.plan, "no current plan", "press Plan first", selected_only=True)
assert bpy.ops.crowd.plan() == {'FINISHED'}
before = result("plan_uid")
curve_a = [tuple(p.co) for p in bpy.data.objects["Agent plan"].data.splines[0].points]
select_only()
expect_error(bpy.ops.crowd.plan, "Re-plan Selected", "select the agents", selected_only=True)
b.trace_pace.speed = 0.7
select_only(bpy.data.objects["Agent.001 plan"])   # a plan curve selects its agent too
assert bpy.ops.crowd.plan(selected_only=True) == {'FINISHED'}
after = result("plan_uid")
assert after.plan_positions[[0, 2]].tobytes() == before.plan_positions[[0, 2]].tobytes()
assert not np.allclose(after.plan_positions[1], before.plan_positions[1])
assert [tuple(p.co) for p in bpy.data.objects["Agent plan"].data.splines[0].points] == curve_a
settings.motion = 'physics'
select_only(b)
expect_error(bpy.ops.crowd.animate, "Animate Selected needs Motion: Kinematic", selected_only=True)
print("OK")
''', tmp_path, timeout=240)


def test_status_text_gives_the_time_left(tmp_path):
    run_bpy('''
from types import SimpleNamespace
from bl_ext.user_default.trace_pace.operators.worker_client import WorkerJob
message = "TRACE plan 2, 2.0 s: denoising step 3/10"
assert WorkerJob.described(SimpleNamespace(message=message, eta=12.4)) == message + ", about 12 s left"
assert WorkerJob.described(SimpleNamespace(message=message, eta=None)) == message
print("OK")
''', tmp_path)


def test_replan_changed_plans_only_the_edited_agents(tmp_path):
    out = run_bpy(CROSSING + '''
print("-- first")
assert bpy.ops.crowd.plan(changed_only=True) == {'FINISHED'}   # no plan yet: everyone
before = result("plan_uid")
uid = settings.plan_uid
print("-- unchanged")
assert bpy.ops.crowd.plan(changed_only=True) == {'CANCELLED'} and settings.plan_uid == uid
(wp,) = crowd_objects.waypoints_of(b, scene)
wp.location = (0.0, 5.0, 0.0)            # only b's waypoint is edited; nothing is selected
select_only()
print("-- edited")
assert bpy.ops.crowd.plan(changed_only=True) == {'FINISHED'}
after = result("plan_uid")
assert after.plan_positions[[0, 2]].tobytes() == before.plan_positions[[0, 2]].tobytes()
assert np.linalg.norm(after.plan_positions[1, -1] - [0.0, 5.0]) < 0.3
assert np.linalg.norm(after.plan_positions[1] - after.plan_positions[0], axis=-1).min() >= 0.58
print("-- animate")
assert bpy.ops.crowd.animate(changed_only=True) == {'FINISHED'}   # nothing changed since: the plan is followed
assert result().plan_positions.tobytes() == after.plan_positions.tobytes()
c.trace_pace.speed = 0.8                 # an agent's own setting counts as an edit
settings.social_distance = 0.5           # and so does a scene setting, for everyone
print("-- scene")
assert bpy.ops.crowd.plan(changed_only=True) == {'FINISHED'}
print("END")
''', tmp_path, timeout=240)
    first, unchanged, edited, animate, scene = re.split(r"(?m)^-- ", out.split("END")[0])[1:]
    assert "everyone planned again: there was no plan to keep" in first, first
    assert "no agent changed since the last plan" in unchanged, unchanged
    assert "Agent.001 planned again, 2 other agents kept" in edited, edited
    assert "(the current plan, not planned again)" in animate, animate
    assert "everyone planned again: more than agents changed" in scene, scene
