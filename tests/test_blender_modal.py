"""Plan / Animate as modal operators (the UI path), driven for real with bpy 5.0.1.

bpy as a module has no window, timers or event loop, so the tests stand in for those: a context whose
window manager records event_timer_add / event_timer_remove / modal_handler_add, a workspace recording
status_text_set, a screen with areas recording tag_redraw, and events of type 'TIMER' / 'ESC' / other,
sent by hand. Everything else (scene, depsgraph, preferences, the window manager's trace_pace_job
state) is the real bpy context; the operator's own `_invoke_modal`, `modal`, `cancel` and `_finish` run
unchanged against a real engine worker process.
"""
from blender_session import run_bpy

STAND_INS = '''
import time
from bl_ext.user_default.trace_pace.operators import crowd_objects, jobs

scene = bpy.context.scene
settings = scene.trace_pace
bpy.data.objects.remove(bpy.data.objects["Cube"])
state = bpy.context.window_manager.trace_pace_job
TMP = Path(os.environ["TMPDIR"])



class Event:
    def __init__(self, type):
        self.type, self.value = type, 'PRESS'


class Timer:
    pass


class WindowManager:
    """Records the timer and modal handler calls; the job state is the real window manager's."""
    def __init__(self):
        self.timers_added, self.timers_removed, self.handlers = [], [], []

    @property
    def trace_pace_job(self):
        return bpy.context.window_manager.trace_pace_job

    def event_timer_add(self, time_step, window=None):
        timer = Timer()
        self.timers_added.append((timer, time_step, window))
        return timer

    def event_timer_remove(self, timer):
        self.timers_removed.append(timer)

    def modal_handler_add(self, op):
        self.handlers.append(op)
        return True


class Workspace:
    def __init__(self):
        self.texts = []

    def status_text_set(self, text):
        self.texts.append(text)


class Area:
    def __init__(self, type):
        self.type, self.redraws = type, 0

    def tag_redraw(self):
        self.redraws += 1


class Screen:
    def __init__(self):
        self.areas = [Area('VIEW_3D'), Area('PROPERTIES')]


class Context:
    """UI pieces are stand-ins; anything else (scene, depsgraph, preferences) is bpy.context's."""
    def __init__(self):
        self.window = object()
        self.window_manager = WindowManager()
        self.workspace = Workspace()
        self.screen = Screen()

    def __getattr__(self, name):
        return getattr(bpy.context, name)


def stand_in(op_class):
    """An object to run op_class's methods on: its settings, and report() recorded."""
    class StandIn(jobs._EngineOperator):
        WITH_MOTION = op_class.WITH_MOTION
        VERB = op_class.VERB
        selected_only = changed_only = False

        def __init__(self):
            self.reports = []

        def report(self, kind, message):
            self.reports.append((set(kind), message))
    for name in ("_invoke_modal", "modal", "cancel", "_finish", "_start"):
        assert getattr(StandIn, name) is getattr(op_class, name), name  # the operator's own code runs
    return StandIn()


def job_folders():
    return sorted(p.name for p in TMP.glob("trace_pace_job_*"))


def scene_state():
    snap = snapshot()
    snap["results"] = (settings.result_uid, settings.plan_uid, settings.bake_state)
    snap["frames"] = (scene.frame_start, scene.frame_end)
    snap["locations"] = sorted((o.name, tuple(round(v, 6) for v in o.location)) for o in bpy.data.objects)
    return snap


def start(op_class, ctx):
    op = stand_in(op_class)
    assert op_class.poll(ctx)
    assert op_class._invoke_modal(op, ctx) == {'RUNNING_MODAL'}, op.reports
    wm = ctx.window_manager
    assert len(wm.timers_added) == 1 and wm.timers_added[0][1:] == (0.1, ctx.window)
    assert wm.handlers == [op] and op._timer is wm.timers_added[0][0]
    assert state.running and state.progress == 0.0 and state.message == "starting the engine"
    assert ctx.workspace.texts == [f"{op.VERB}: starting the engine (Esc to cancel)"]
    assert not op_class.poll(ctx)  # a second run is refused while this one runs
    assert len(job_folders()) == 1
    return op


def timer_step(op_class, op, ctx):
    """One timer tick; returns the operator's answer and the (progress, message, status text) it left."""
    result = op_class.modal(op, ctx, Event('TIMER'))
    return result, (state.progress, state.message, ctx.workspace.texts[-1])


def run_to_end(op_class, op, ctx, limit=150.0):
    """Tick until the operator ends; checks a mouse move mid-run is passed through untouched."""
    seen, passed_through, t0 = [], False, time.time()
    while True:
        time.sleep(0.02)
        result, step = timer_step(op_class, op, ctx)
        if result != {'RUNNING_MODAL'}:
            return result, seen, passed_through
        seen.append(step)
        if not passed_through and 0.0 < state.progress < 1.0:
            n_texts, before = len(ctx.workspace.texts), (state.progress, state.message)
            assert op_class.modal(op, ctx, Event('MOUSEMOVE')) == {'PASS_THROUGH'}
            assert op_class.modal(op, ctx, Event('LEFTMOUSE')) == {'PASS_THROUGH'}
            assert len(ctx.workspace.texts) == n_texts and (state.progress, state.message) == before
            assert not op._job.worker.done and not ctx.window_manager.timers_removed
            passed_through = True
        assert time.time() - t0 < limit, f"{op.VERB} did not finish in {limit} s: {seen[-3:]}"


def check_progress(op, ctx, seen):
    fractions = [s[0] for s in seen]
    assert fractions == sorted(fractions), fractions  # never goes back
    assert any(0.0 < f < 1.0 for f in fractions), fractions  # seen part way
    assert len(set(fractions)) >= 2 and len({s[1] for s in seen}) >= 2, seen  # it moved and said so
    for f, m, text in seen:
        assert text == f"{op.VERB} {f:.0%}: {m} (Esc to cancel)", (text, f, m)
    redraws = ctx.screen.areas[0].redraws
    assert redraws == len(seen) and ctx.screen.areas[1].redraws == 0, (redraws, len(seen))


def check_closed(op, ctx):
    """After the end: timer removed, status bar cleared, job state idle, job folder gone."""
    wm = ctx.window_manager
    assert wm.timers_removed == [op._timer], wm.timers_removed
    assert ctx.workspace.texts[-1] is None and None not in ctx.workspace.texts[:-1]
    assert not state.running
    assert jobs.CROWD_OT_plan.poll(ctx) and jobs.CROWD_OT_animate.poll(ctx)
    assert not op._job.folder.exists() and job_folders() == [], job_folders()
'''


def test_modal_plan_and_animate_follow_progress_and_apply(tmp_path):
    (tmp_path / "tmp").mkdir()
    run_bpy(STAND_INS + '''
# Enough agents and time that the engine takes a while (ORCA reports every 10 plan frames, motion
# matching every frame), so timer ticks 20 ms apart catch it part way whatever the machine's speed.
settings.duration = 30.0
a = agent(-3.0, 0.0, goal=(3.0, 0.5))
b = agent(0.0, 3.0, heading=-1.57, goal=(0.0, -3.0))
c = agent(3.0, -2.0, heading=3.14, goal=(-3.0, -2.0))
agents = [a, b, c] + [agent(-9.0 + i % 4 * 1.5, -9.0 + i // 4 * 1.5, goal=(9.0, 9.0 - i)) for i in range(17)]
bpy.ops.mesh.primitive_plane_add(size=40.0, location=(0.0, 0.0, 0.0))
settings.terrain = bpy.context.active_object
N = len(agents)

# Plan.
ctx = Context()
before = scene_state()
op = start(jobs.CROWD_OT_plan, ctx)
assert scene_state() == before  # nothing applied while the worker runs
result, seen, passed = run_to_end(jobs.CROWD_OT_plan, op, ctx)
assert result == {'FINISHED'}, op.reports
assert passed, seen
check_progress(op, ctx, seen)
assert any(m.startswith("ORCA plan 1, 0.0 s: ORCA ") for _, m, _ in seen), seen  # which plan and stage run
check_closed(op, ctx)
assert op.reports == [({'INFO'}, f"Plan: {N} agents")], op.reports
plans = sorted(o.name for o in bpy.data.collections["Crowd Plans"].objects)
assert plans == sorted(f"{o.name} plan" for o in agents), plans
spline = bpy.data.objects[f"{a.name} plan"].data.splines[0]
assert abs(spline.points[0].co.x + 3.0) < 0.05 and spline.points[len(spline.points) - 1].co.x > 1.0
assert "Crowd" not in bpy.data.collections
assert stored("plan_uid").is_file() and stored("plan_uid").parent.parent == TMP  # this session's, until saved

# Plan with TRACE (bundled weights; few samples and steps, one horizon, so it is quick), every panel option passed.
settings.planner, settings.samples, settings.steps, settings.duration = 'trace', 2, 2, 4.0
settings.selection = 'scene'
ctx = Context()
op = start(jobs.CROWD_OT_plan, ctx)
result, seen, passed = run_to_end(jobs.CROWD_OT_plan, op, ctx)
assert result == {'FINISHED'}, op.reports
assert op.reports == [({'INFO'}, f"Plan: {N} agents")], op.reports
from bl_ext.user_default.trace_pace.trace_pace_addon.result import CrowdResult
assert CrowdResult.load(stored("plan_uid")).planner == "trace"
settings.planner, settings.duration = 'orca', 30.0

# Animate.
ctx = Context()
op = start(jobs.CROWD_OT_animate, ctx)
assert "Crowd" not in bpy.data.collections
result, seen, passed = run_to_end(jobs.CROWD_OT_animate, op, ctx)
assert result == {'FINISHED'}, op.reports
assert passed, seen
check_progress(op, ctx, seen)
check_closed(op, ctx)
assert op.reports == [({'INFO'}, f"Animate: {N} agents")], op.reports
crowd = bpy.data.collections["Crowd"].objects
rigs = sorted(o.name for o in crowd if o.type == 'ARMATURE')
assert rigs == sorted(f"{o.name} rig" for o in agents), rigs
assert len([o for o in crowd if o.type == 'MESH']) == N
assert all(o.animation_data and o.animation_data.action for o in crowd if o.type == 'ARMATURE')
assert scene.frame_end - scene.frame_start + 1 == 30 * 24 + 1
print("OK")
''', tmp_path, timeout=300, env={"TMPDIR": str(tmp_path / "tmp")})


def test_modal_esc_and_cancel_stop_the_worker_and_change_nothing(tmp_path):
    (tmp_path / "tmp").mkdir()
    run_bpy(STAND_INS + '''
settings.duration = 600.0
for i in range(150):  # long enough to be caught mid-run (ORCA, 150 agents, 10 minutes of crowd)
    agent(i % 15 * 1.5, i // 15 * 1.5, goal=(50.0, 50.0))


def until_running(op_class, op, ctx, limit=120.0):
    """Tick until the worker reports progress; it must still be running then."""
    t0 = time.time()
    while state.progress <= 0.0:
        time.sleep(0.05)
        result, _ = timer_step(op_class, op, ctx)
        assert result == {'RUNNING_MODAL'}, (result, op.reports)
        assert time.time() - t0 < limit, "the worker never reported progress"
    assert not op._job.worker.done, "the long job finished before it could be cancelled"
    assert ctx.workspace.texts[-1].endswith("(Esc to cancel)")


# ESC mid-run.
for op_class in (jobs.CROWD_OT_animate, jobs.CROWD_OT_plan):
    ctx = Context()
    before = scene_state()
    op = start(op_class, ctx)
    until_running(op_class, op, ctx)
    worker = op._job.worker
    t0 = time.time()
    assert op_class.modal(op, ctx, Event('ESC')) == {'CANCELLED'}, op.reports
    assert time.time() - t0 < 15.0
    assert worker.done and worker.cancelled and worker.result is None
    assert worker.process.returncode == 2, worker.process.returncode  # the worker's own "cancelled" exit
    assert op.reports == [({'WARNING'}, f"{op.VERB} cancelled: the scene is unchanged")], op.reports
    check_closed(op, ctx)
    assert scene_state() == before
    assert "Crowd" not in bpy.data.collections and "Crowd Plans" not in bpy.data.collections
    assert not (TMP / "trace_pace_results").exists()  # no result was kept

# Blender closing the operator mid-run (file load, quit): cancel() stops the worker, changes nothing.
ctx = Context()
before = scene_state()
op = start(jobs.CROWD_OT_plan, ctx)
until_running(jobs.CROWD_OT_plan, op, ctx)
jobs.CROWD_OT_plan.cancel(op, ctx)
worker = op._job.worker
assert worker.done and worker.cancelled and worker.process.returncode == 2
assert ctx.window_manager.timers_removed == [op._timer] and not state.running
assert not op._job.folder.exists() and job_folders() == []
assert op.reports == [] and scene_state() == before
print("OK")
''', tmp_path, timeout=300, env={"TMPDIR": str(tmp_path / "tmp")})
