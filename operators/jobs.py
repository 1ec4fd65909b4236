"""Plan and Animate: run the engine in a worker process, then apply its result in one undo step.

With a UI they are modal (progress in the status bar, ESC cancels) and Blender stays responsive; in
background mode (`blender --background`, bpy as a module) timers never fire, so they run synchronously.
Nothing in the scene changes until a result has arrived; a failed or cancelled run changes nothing.
"""
import hashlib
import json
import shutil
import tempfile
from pathlib import Path

import bpy
from bpy.props import BoolProperty, EnumProperty

from ..panels import preferences
from . import apply_result, crowd_objects, result_store, scene_from_blender, worker_client
from .scene_from_blender import BlenderSceneError
from .worker_client import ADDON_DIR, WorkerError

MOTION_DATABASE = ADDON_DIR / "assets" / "motion" / "motion_db.npz"  # the engine's defaults, checked early
BUNDLED_WEIGHTS = ADDON_DIR / "assets" / "trace" / "trace.pt"
BUNDLED_POLICY = ADDON_DIR / "assets" / "pace" / "tracker.pt"  # the engine's default physics policy
TRAIN_POLICY = "python -m trace_pace_addon train pace --config configs/pace_tracker.json"


def trace_weights(context) -> Path:
    prefs = preferences.get(context)
    custom = prefs.trace_weights if prefs is not None else ""
    if custom:
        path = Path(worker_client.bpy_abspath(custom))
        if not path.is_file():
            raise WorkerError(f"TRACE weights file '{custom}' (add-on preference) does not exist")
        return path
    if not BUNDLED_WEIGHTS.is_file():
        raise WorkerError(f"TRACE weights file missing: {BUNDLED_WEIGHTS} "
                          "(set one in the add-on preferences, or plan with ORCA)")
    return BUNDLED_WEIGHTS


def physics_policy(context) -> Path:
    """The physics tracker policy file (add-on preference, else the bundled one); a clear error if missing."""
    prefs = preferences.get(context)
    custom = prefs.pace_policy if prefs is not None else ""
    if custom:
        path = Path(worker_client.bpy_abspath(custom))
        if not path.is_file():
            raise WorkerError(f"Physics policy file '{custom}' (add-on preference) does not exist")
        return path
    if not BUNDLED_POLICY.is_file():
        raise WorkerError(f"Physics policy file missing: {BUNDLED_POLICY} (set Physics Policy in the add-on "
                          f"preferences, train one with `{TRAIN_POLICY}`, or choose Kinematic motion)")
    return BUNDLED_POLICY


def engine_python(context) -> str:
    prefs = preferences.get(context)
    return worker_client.resolve_interpreter(prefs.python_path if prefs is not None else "")


def plan_signature(data: dict, folder: Path, planner_args: list) -> str:
    """What a plan depends on: the scene as the engine gets it (terrain file included) and the planner's
    settings. Animate reuses the current plan while this is unchanged."""
    h = hashlib.sha1(json.dumps(data, sort_keys=True).encode())
    if data.get("terrain"):
        h.update((folder / data["terrain"]["mesh"]).read_bytes())
    h.update(repr([str(a) for a in planner_args]).encode())
    return h.hexdigest()


def agent_digests(data: dict, folder: Path, planner_args: list) -> dict:
    """What each agent's plan depends on beyond the other agents: {"scene": digest of all but the agents
    (obstacles, terrain, guidance, duration, planner settings), "agents": {id: digest of the agent and its
    group}}. Re-plan Changed plans again the agents whose digest changed while "scene" stays the same."""
    rest = {k: v for k, v in data.items() if k not in ("agents", "groups")}
    group_of = {m: sorted(g) for g in data.get("groups", []) for m in g}
    agents = {a["id"]: hashlib.sha1(json.dumps([a, group_of.get(a["id"])], sort_keys=True).encode()).hexdigest()
              for a in data["agents"]}
    return {"scene": plan_signature(rest, folder, planner_args), "agents": agents}


class NothingToDo(WorkerError):
    """The run would change nothing (Re-plan Changed with no agent changed); reported as information."""


def selected_agents(context) -> list:
    """Names of the agents the artist selected: directly, or through a waypoint, plan curve or rig of theirs."""
    chosen = set()
    for ob in context.selected_objects:
        tp = ob.trace_pace
        if tp.role == 'AGENT':
            chosen.add(ob.name)
        elif tp.role == 'WAYPOINT' and tp.agent is not None:
            chosen.add(tp.agent.name)
        elif tp.role in ('PLAN', 'BAKED') and tp.source:
            chosen.add(tp.source)
    return [ob.name for ob in crowd_objects.agents(context.scene) if ob.name in chosen]


class _EngineJob:
    """A prepared run: its folder, worker arguments and the field -> object names for error reports.

    `agents` 'SELECTED' / 'CHANGED': only the selected agents, or those edited since the current plan (an
    agent's own settings, waypoints or group), are planned (and animated); the others keep their paths from
    the current plan (Plan) or the baked crowd (Animate, while the bake is current: their rigs are kept too)
    and are avoided where they walk. 'CHANGED' plans everyone when more than agents changed (`everyone`
    says why)."""

    def __init__(self, context, with_motion: bool, agents: str = 'ALL'):
        settings = context.scene.trace_pace
        self.folder = Path(tempfile.mkdtemp(prefix="trace_pace_job_"))
        self.reused_plan = False
        self.only = self.rebake_only = None
        self.everyone = ""
        try:
            data, self.names = scene_from_blender.read_scene(context, self.folder)
            planner = ["--planner", settings.planner]
            if settings.planner == 'trace':
                planner += ["--weights", trace_weights(context), "--samples", settings.samples,
                            "--steps", settings.steps, "--cfg-weight", settings.cfg_weight,
                            "--guidance-mode", settings.guidance_mode, "--selection", settings.selection]
                if settings.solver != 'auto':  # auto: the engine picks eta and the guidance step for the steps
                    planner += ["--solver", settings.solver, "--eta", settings.eta,
                                "--guidance-scale", settings.guidance_scale]
                if settings.warm_steps:  # 0: off, the engine's default
                    planner += ["--warm-steps", settings.warm_steps]
            self.signature = plan_signature(data, self.folder, planner)
            self.digests = agent_digests(data, self.folder, planner)
            args = ["--scene", self.folder / "scene.json", "--out", self.folder / "result.npz"] + planner
            # The plan reused only where motion follows it as it is (physics replans from the bodies).
            self.reusable = not with_motion or settings.motion == 'kinematic'
            plan = result_store.path_of(settings.plan_uid)
            if agents == 'CHANGED':
                self.only = self._changed(settings, with_motion)
            elif agents == 'SELECTED':
                self.only = selected_agents(context)
                if not self.only:
                    raise WorkerError(f"{self._verb(with_motion, agents)}: select the agents to plan again (or a "
                                      "waypoint, plan curve or rig of theirs)")
            if self.only:
                args += self._lock_others(context, with_motion, agents)
            elif with_motion and self.reusable and plan is not None and settings.plan_signature == self.signature:
                args += ["--plan-from", plan]
                self.reused_plan = True
            if with_motion:
                if not MOTION_DATABASE.is_file():  # physics follows a kinematic reference too
                    raise WorkerError(f"Motion database missing: {MOTION_DATABASE} (needed by {settings.motion} motion)")
                if settings.motion == 'physics':
                    args += ["--policy", physics_policy(context), "--clearance", round(settings.physics_clearance, 3)]
                    if not settings.physics_speed_cap:
                        args += ["--speed-cap", 0]  # the engine's default is the tracker's own training speed
                    if settings.planner == 'trace' and not settings.physics_value_guidance:
                        args.append("--no-value-guidance")  # on by default in the engine over terrain
                args += ["--motion", settings.motion, "--bodies"]
            prefs = preferences.get(context)
            if prefs is not None and prefs.allow_outside_files:  # the artist's explicit choice (issue 14)
                args.append("--allow-outside-files")
            python = engine_python(context)
            (self.folder / "scene.json").write_text(json.dumps(data))
            self.worker = worker_client.WorkerJob(python, args, self.folder)
        except Exception:
            self.discard()
            raise

    @staticmethod
    def _verb(with_motion: bool, agents: str) -> str:
        return ("Animate " if with_motion else "Re-plan ") + agents.title()

    def _changed(self, settings, with_motion: bool) -> list:
        """The agents edited since the current plan; [] (and `everyone` says why) when all must be planned."""
        stored = json.loads(settings.plan_agents) if settings.plan_agents else None
        now = self.digests
        if stored is None or result_store.path_of(settings.plan_uid) is None:
            self.everyone = "there was no plan to keep"
        elif stored["scene"] != now["scene"]:
            self.everyone = "more than agents changed (obstacles, terrain, settings or planner)"
        elif set(stored["agents"]) != set(now["agents"]):
            self.everyone = "agents were added, removed or renamed"
        else:
            changed = [a for a, digest in now["agents"].items() if stored["agents"][a] != digest]
            if not changed and not with_motion:
                raise NothingToDo("Re-plan Changed: no agent changed since the last plan")
            return changed  # none changed: Animate follows the current plan
        return []

    def _lock_others(self, context, with_motion: bool, agents: str) -> list:
        settings = context.scene.trace_pace
        verb = self._verb(with_motion, agents)
        if with_motion and settings.motion == 'physics':
            raise WorkerError(f"{verb} needs Motion: Kinematic (physics simulates every body together: Animate "
                              "everyone)")
        baked = with_motion and settings.bake_state == 'CURRENT'
        earlier = result_store.path_of(settings.result_uid if baked else settings.plan_uid)
        if earlier is None:
            raise WorkerError(f"{verb}: there is no current plan to keep the other agents on: press Plan first")
        if baked:  # the others' motion comes from the baked result: their rigs stay as they are
            self.rebake_only = set(self.only)
        return ["--plan-from", earlier] + [x for name in self.only for x in ("--only", name)]

    def error_message(self) -> str:
        return scene_from_blender.name_the_object(self.worker.error, self.names)

    def discard(self):
        shutil.rmtree(self.folder, ignore_errors=True)


class _EngineOperator:
    """Shared modal/synchronous driver; subclasses set WITH_MOTION and a verb for messages."""
    WITH_MOTION = False
    VERB = ""
    _timer = None
    _job = None

    @classmethod
    def poll(cls, context):
        return not context.window_manager.trace_pace_job.running

    def _start(self, context) -> bool:
        agents = 'SELECTED' if self.selected_only else 'CHANGED' if self.changed_only else 'ALL'
        try:
            self._job = _EngineJob(context, self.WITH_MOTION, agents)
        except NothingToDo as e:
            self.report({'INFO'}, str(e))
            return False
        except (BlenderSceneError, WorkerError) as e:
            self.report({'ERROR'}, str(e))
            return False
        return True

    def _finish(self, context) -> set:
        job = self._job
        try:
            if job.worker.cancelled:
                self.report({'WARNING'}, f"{self.VERB} cancelled: the scene is unchanged")
                return {'CANCELLED'}
            if job.worker.error is not None:
                self.report({'ERROR'}, job.error_message())
                return {'CANCELLED'}
            settings = context.scene.trace_pace
            try:
                result = apply_result.apply_result(context, str(job.folder / "result.npz"), move=True,
                                                   stale_bake=getattr(self, "baked_crowd", 'KEEP'),
                                                   only=job.rebake_only)
            except (ValueError, OSError) as e:
                self.report({'ERROR'}, f"Could not apply the result: {e}")
                return {'CANCELLED'}
            if job.reusable:
                settings.plan_signature = job.signature
            settings.plan_agents = json.dumps(job.digests)
            status = settings.physics_status
            text = f"{self.VERB}: {result.num_agents} agents"
            if job.only:
                kept = result.num_agents - len(job.only)
                text = f"{self.VERB}: {', '.join(job.only)} planned again, {kept} other agent{'s' * (kept != 1)} kept"
            if job.everyone:
                text += f" (everyone planned again: {job.everyone})"
            if job.reused_plan:
                text += " (the current plan, not planned again)"
            if settings.bake_state == 'STALE':
                text += "; the baked crowd is out of date (press Animate to follow the new plan)"
            self.report({'INFO'}, text + (f"; {status}" if status else ""))
            return {'FINISHED'}
        finally:
            job.discard()

    def execute(self, context):
        if not self._start(context):
            return {'CANCELLED'}
        shown = [-1]

        def log(fraction, message):  # background jobs have no status bar: a line per 10%
            if int(fraction * 10) > shown[0]:
                shown[0] = int(fraction * 10)
                print(f"{self.VERB} {fraction:4.0%} {self._job.worker.described()}", flush=True)

        self._job.worker.wait(on_progress=log if bpy.app.background else None)
        return self._finish(context)

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        return self._invoke_modal(context)

    def _invoke_modal(self, context):
        """Start the worker and the timer that `modal` polls it on (needs only what `context` gives)."""
        if not self._start(context):
            return {'CANCELLED'}
        state = context.window_manager.trace_pace_job
        state.running, state.progress, state.message = True, 0.0, "starting the engine"
        self._timer = context.window_manager.event_timer_add(0.1, window=context.window)
        context.window_manager.modal_handler_add(self)
        context.workspace.status_text_set(f"{self.VERB}: starting the engine (Esc to cancel)")
        return {'RUNNING_MODAL'}

    def modal(self, context, event):
        worker = self._job.worker
        if event.type == 'ESC':
            worker.cancel()
        elif event.type != 'TIMER':
            return {'PASS_THROUGH'}
        if not worker.poll():
            state = context.window_manager.trace_pace_job
            state.progress, state.message = worker.fraction, worker.described()
            context.workspace.status_text_set(f"{self.VERB} {worker.fraction:.0%}: {state.message} (Esc to cancel)")
            for area in context.screen.areas:
                if area.type == 'VIEW_3D':
                    area.tag_redraw()
            return {'RUNNING_MODAL'}
        context.window_manager.event_timer_remove(self._timer)
        context.window_manager.trace_pace_job.running = False
        context.workspace.status_text_set(None)
        return self._finish(context)

    def cancel(self, context):  # Blender is closing the operator (e.g. file load): stop the worker
        if self._job is not None:
            self._job.worker.cancel()
            self._job.discard()
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
        context.window_manager.trace_pace_job.running = False


SELECTED_ONLY = BoolProperty(name="Selected Only", description="Plan (and animate) only the selected agents; the "
                             "others keep their current paths (and baked motion) and are avoided where they walk")
CHANGED_ONLY = BoolProperty(name="Changed Only", description="Plan (and animate) only the agents edited since the "
                            "current plan (their settings, waypoints or group); the others keep their paths (and "
                            "baked motion). Everyone is planned when more than agents changed")


# No 'REGISTER': Repeat Last / Adjust Last Operation would run the engine through `execute`, synchronously,
# freezing the interface; one undo step per run still comes from 'UNDO'.
class CROWD_OT_plan(_EngineOperator, bpy.types.Operator):
    """Plan every agent's path and show the plans as curves (nothing is baked; a baked crowd is marked out of date)"""
    bl_idname = "crowd.plan"
    bl_label = "Plan"
    bl_options = {'UNDO'}
    baked_crowd: EnumProperty(name="Baked Crowd", description="What happens to a baked crowd the new plan replaces",
                              items=(('KEEP', "Keep, Marked Out of Date", "Keep the rigs; export refuses them until "
                                                                          "Animate follows the new plan"),
                                     ('REMOVE', "Remove", "Delete the baked rigs")), default='KEEP')
    selected_only: SELECTED_ONLY
    changed_only: CHANGED_ONLY
    WITH_MOTION = False
    VERB = "Plan"


class CROWD_OT_animate(_EngineOperator, bpy.types.Operator):
    """Give every agent full-body motion along the current plan (planning first if the scene changed) and bake it onto SMPL-rigged armatures in the Crowd collection"""
    bl_idname = "crowd.animate"
    bl_label = "Animate"
    bl_options = {'UNDO'}
    selected_only: SELECTED_ONLY
    changed_only: CHANGED_ONLY
    WITH_MOTION = True
    VERB = "Animate"


class CROWD_OT_check_engine(bpy.types.Operator):
    """Check that the engine's Python has every dependency"""
    bl_idname = "crowd.check_engine"
    bl_label = "Check Engine"

    def execute(self, context):
        try:
            python = engine_python(context)
        except WorkerError as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        self.report({'INFO'}, f"Engine Python OK: {python}")
        return {'FINISHED'}


CLASSES = (CROWD_OT_plan, CROWD_OT_animate, CROWD_OT_check_engine)
