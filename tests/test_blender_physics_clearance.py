"""The panel's Physics Clearance, Physics Speed Cap and Physics Value Guidance reach the engine worker's command line
for physics motion only, with bpy."""
from blender_session import CAPTURE, run_bpy


def test_physics_clearance_reaches_the_worker_for_physics_motion(tmp_path):
    run_bpy(CAPTURE + '''

def job_args():
    jobs._EngineJob(bpy.context, True).discard()
    return seen[-1]

settings.motion = 'kinematic'
assert "--clearance" not in job_args(), seen[-1]
settings.motion = 'physics'
args = job_args()
from bl_ext.user_default.trace_pace.trace_pace_addon.clearance import PHYSICS_CLEARANCE
assert abs(settings.physics_clearance - PHYSICS_CLEARANCE) < 1e-6, settings.physics_clearance  # the engine's
assert abs(worker.build_parser().parse_args(args).clearance - PHYSICS_CLEARANCE) < 1e-6, args
settings.physics_clearance = 0.0
assert worker.build_parser().parse_args(job_args()).clearance == 0.0, seen[-1]
# the speed cap: on by default (the engine's default, the tracker's training speed), off sends 0
assert settings.physics_speed_cap and worker.build_parser().parse_args(args).speed_cap is None, args
settings.physics_speed_cap = False
assert worker.build_parser().parse_args(job_args()).speed_cap == 0.0, seen[-1]
settings.motion = 'kinematic'
assert "--speed-cap" not in job_args(), seen[-1]
# value guidance: the engine's default (on) unless unticked, for TRACE's closed loop only
settings.motion, settings.planner = 'physics', 'trace'
assert settings.physics_value_guidance and worker.build_parser().parse_args(job_args()).value_guidance is None, seen[-1]
settings.physics_value_guidance = False
assert worker.build_parser().parse_args(job_args()).value_guidance is False, seen[-1]
settings.planner = 'orca'
assert "--no-value-guidance" not in job_args(), seen[-1]
print("OK")
''', tmp_path)
