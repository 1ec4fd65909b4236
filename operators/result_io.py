"""Apply a CrowdResult file to the scene, export the crowd to USD (File > Export > Crowd (USD)), clear."""
import shutil
import tempfile
from pathlib import Path

import bpy
from bpy.props import BoolProperty, EnumProperty, StringProperty
from bpy_extras.io_utils import ExportHelper

from ..trace_pace_addon.result import CrowdResult, ResultError
from . import apply_result, crowd_objects, result_store, scene_export, worker_client
from .jobs import engine_python
from .scene_export import ExportError
from .worker_client import WorkerError

USD_SUFFIXES = (".usd", ".usdc", ".usda")
STALE_MESSAGE = ("The baked crowd is out of date: Plan ran after Animate, so the rigs do not follow the paths "
                 "shown. Press Animate to bake the new plan, remove the baked crowd (Clear > Baked Crowd), or "
                 "tick 'Include Out-of-Date Bake' in the export options to write it as it is")


def _run_worker(context, args: list) -> None:
    """Run the worker to the end (these jobs take seconds); raise WorkerError with its message."""
    folder = Path(tempfile.mkdtemp(prefix="trace_pace_io_"))
    try:
        job = worker_client.WorkerJob(engine_python(context), args, folder)
        job.wait()
        if job.error is not None:
            raise WorkerError(job.error)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


class CROWD_OT_apply_result(bpy.types.Operator):
    """Show and bake a CrowdResult .npz made elsewhere (e.g. by the command line), replacing the current one"""
    bl_idname = "crowd.apply_result"
    bl_label = "Apply Result File"
    bl_options = {'REGISTER', 'UNDO'}
    filepath: StringProperty(subtype='FILE_PATH')
    filter_glob: StringProperty(default="*.npz", options={'HIDDEN'})

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def execute(self, context):
        src = Path(worker_client.bpy_abspath(self.filepath))
        folder = Path(tempfile.mkdtemp(prefix="trace_pace_apply_"))
        try:
            result = CrowdResult.load(src)
            move = False
            if result.has_motion and result.bodies is None:
                prepared = folder / "prepared.npz"
                _run_worker(context, ["--from-result", src, "--out", prepared, "--bodies"])
                src, move = prepared, True
            apply_result.apply_result(context, str(src), move=move)
        except (ResultError, WorkerError, ValueError, OSError) as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        return {'FINISHED'}


class CROWD_OT_export_usd(bpy.types.Operator, ExportHelper):
    """Export the baked crowd as it is in the scene (rigs, their keys and edits) to USD (UsdSkel)"""
    bl_idname = "crowd.export_usd"
    bl_label = "Export Crowd (USD)"
    filename_ext = ".usdc"
    filter_glob: StringProperty(default="*.usd;*.usdc;*.usda", options={'HIDDEN'})
    method: EnumProperty(name="Writer", items=(
        ('ENGINE', "Crowd (UsdSkel)", "The add-on's UsdSkel writer: true rest pose, SMPL joint order, one "
                                      "skinned body per agent, fast"),
        ('BLENDER', "Blender", "Blender's own USD exporter on the baked rigs and bodies")), default='ENGINE')
    source: EnumProperty(name="Motion From", items=(
        ('AUTO', "Automatic", "The engine result the rigs were baked from while nothing was edited since "
                              "(fast); else the rigs as the scene evaluates them"),
        ('SCENE', "Scene", "Always the rigs as the scene evaluates them, frame by frame")), default='AUTO')
    instanced: BoolProperty(name="Instanced", description="One prototype body per shape, instanced agents "
                            "(smaller files; Blender cannot re-import them)")
    include_stale: BoolProperty(name="Include Out-of-Date Bake",
                                description="Export the baked crowd even though Plan ran after it was baked")

    def check(self, context):
        if Path(self.filepath).suffix.lower() in USD_SUFFIXES:
            return False
        return super().check(context)

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.prop(self, "method")
        col = layout.column()
        col.active = self.method == 'ENGINE'
        col.prop(self, "source")
        col.prop(self, "instanced")
        layout.prop(self, "include_stale")

    def execute(self, context):
        out = Path(worker_client.bpy_abspath(self.filepath))
        if out.suffix not in USD_SUFFIXES:
            self.report({'ERROR'}, f"USD file '{out.name}' must end in .usd, .usdc or .usda")
            return {'CANCELLED'}
        scene = context.scene
        settings = scene.trace_pace
        crowd_objects.remove_orphans()  # the bodies of rigs deleted since the last update
        rigs = scene_export.baked_rigs(scene)
        if not rigs:
            self.report({'ERROR'}, "Nothing to export: the scene has no baked crowd (press Animate, or Apply File)")
            return {'CANCELLED'}
        if settings.bake_state == 'STALE' and not self.include_stale:
            self.report({'ERROR'}, STALE_MESSAGE)
            return {'CANCELLED'}
        if self.method == 'BLENDER':
            return self._blender_export(context, out, rigs)
        fps = scene_export.scene_fps(scene)
        stored = result_store.path_of(settings.result_uid)
        fast = (self.source == 'AUTO' and stored is not None and settings.bake_fingerprint
                and scene_export.fingerprint(scene) == settings.bake_fingerprint)
        folder = Path(tempfile.mkdtemp(prefix="trace_pace_usd_"))
        try:
            if fast:
                args = ["--from-result", stored, "--fps", repr(fps)]
            else:
                sampled = scene_export.sample_scene(context, rigs).save(folder / "scene_motion.npz")
                args = ["--from-result", sampled]
            args += ["--usd", out, "--frame-start", scene.frame_start] + (["--instanced"] if self.instanced else [])
            _run_worker(context, args)
        except (ExportError, ResultError, WorkerError) as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        how = "from the baked result" if fast else "sampled from the scene"
        self.report({'INFO'}, f"Wrote {out}: {len(rigs)} agents, frames {scene.frame_start}-{scene.frame_end} "
                              f"at {fps:g} fps ({how})")
        return {'FINISHED'}

    def _blender_export(self, context, out: Path, rigs: list):
        baked = [ob for ob in context.scene.objects if ob.trace_pace.role == 'BAKED']
        for ob in context.selected_objects:
            ob.select_set(False)
        for ob in baked:
            ob.select_set(True)
        options = {}
        props = bpy.ops.wm.usd_export.get_rna_type().properties
        for key in ("convert_world_material", "export_lights", "export_cameras"):  # the crowd only
            if key in props:
                options[key] = False
        bpy.ops.wm.usd_export(filepath=str(out), selected_objects_only=True, export_animation=True, **options)
        self.report({'INFO'}, f"Wrote {out} (Blender's exporter: {len(rigs)} agents)")
        return {'FINISHED'}


class CROWD_FH_usd(bpy.types.FileHandler):
    """Crowd (USD) among the exporters Blender offers for a collection (Collection properties > Exporters)"""
    bl_idname = "CROWD_FH_usd"
    bl_label = "Crowd (USD)"
    bl_export_operator = "crowd.export_usd"
    bl_file_extensions = ".usdc;.usd;.usda"


def menu_export(self, context):
    self.layout.operator(CROWD_OT_export_usd.bl_idname, text="Crowd (USD)")


class CROWD_OT_clear(bpy.types.Operator):
    """Remove the plan curves and/or the baked crowd"""
    bl_idname = "crowd.clear"
    bl_label = "Clear"
    bl_options = {'REGISTER', 'UNDO'}
    what: EnumProperty(items=(('ALL', "All", ""), ('PLAN', "Plans", ""), ('BAKED', "Baked Crowd", "")))

    def execute(self, context):
        roles = ('PLAN', 'BAKED') if self.what == 'ALL' else (self.what,)
        removed = sum(crowd_objects.remove_role(role) for role in roles)
        settings = context.scene.trace_pace
        if 'BAKED' in roles:
            apply_result.forget_bake(context.scene)
        if 'PLAN' in roles:
            settings.plan_uid = settings.plan_signature = ""
        self.report({'INFO'}, f"Removed {removed} objects")
        return {'FINISHED'}


CLASSES = (CROWD_OT_apply_result, CROWD_OT_export_usd, CROWD_FH_usd, CROWD_OT_clear)


def register_menus():
    bpy.types.TOPBAR_MT_file_export.append(menu_export)


def unregister_menus():
    bpy.types.TOPBAR_MT_file_export.remove(menu_export)
