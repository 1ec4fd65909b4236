"""Apply a CrowdResult file to the scene, export the crowd to USD, and clear what the add-on made."""
import shutil
import tempfile
from pathlib import Path

import bpy
from bpy.props import BoolProperty, EnumProperty, StringProperty

from ..trace_pace_addon.result import CrowdResult, ResultError
from . import apply_result, crowd_objects, physics_outcome, worker_client
from .jobs import engine_python
from .worker_client import WorkerError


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
        try:
            result = CrowdResult.load(src)
            if result.has_motion and "bake_rest_joints" not in result.extras:
                from .jobs import results_folder
                prepared = results_folder() / f"{src.stem}_bake.npz"
                _run_worker(context, ["--from-result", src, "--out", prepared, "--bodies"])
                src = prepared
            apply_result.apply_result(context, str(src))
        except (ResultError, WorkerError, ValueError, OSError) as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        return {'FINISHED'}


class CROWD_OT_export_usd(bpy.types.Operator):
    """Export the animated crowd to USD"""
    bl_idname = "crowd.export_usd"
    bl_label = "Export Crowd USD"
    filepath: StringProperty(subtype='FILE_PATH')
    filter_glob: StringProperty(default="*.usd;*.usdc;*.usda", options={'HIDDEN'})
    method: EnumProperty(name="Writer", items=(
        ('ENGINE', "Engine (UsdSkel)", "The engine's UsdSkel writer: true rest pose, SMPL joint order, fast"),
        ('BLENDER', "Blender", "Blender's own USD exporter on the baked Crowd collection")), default='ENGINE')
    instanced: BoolProperty(name="Instanced", description="Engine writer: one prototype, instanced agents "
                            "(smaller files; Blender cannot re-import them)")

    def invoke(self, context, event):
        if not self.filepath:
            self.filepath = bpy.path.ensure_ext(bpy.path.display_name_sanitize(context.scene.name), ".usdc")
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def execute(self, context):
        out = Path(worker_client.bpy_abspath(self.filepath))
        if out.suffix not in (".usd", ".usdc", ".usda"):
            self.report({'ERROR'}, f"USD file '{out.name}' must end in .usd, .usdc or .usda")
            return {'CANCELLED'}
        if self.method == 'BLENDER':
            return self._blender_export(context, out)
        source = context.scene.trace_pace.result_path
        if not source or not Path(source).is_file():
            self.report({'ERROR'}, "No animated result to export: run Animate first")
            return {'CANCELLED'}
        folder = Path(tempfile.mkdtemp(prefix="trace_pace_usd_"))
        try:
            args = ["--from-result", source, "--out", folder / "result.npz", "--usd", out]
            _run_worker(context, args + (["--instanced"] if self.instanced else []))
        except WorkerError as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        self.report({'INFO'}, f"Wrote {out}")
        return {'FINISHED'}

    def _blender_export(self, context, out: Path):
        baked = [ob for ob in context.scene.objects if ob.trace_pace.role == 'BAKED']
        if not baked:
            self.report({'ERROR'}, "No baked crowd to export: run Animate first")
            return {'CANCELLED'}
        for ob in context.selected_objects:
            ob.select_set(False)
        for ob in baked:
            ob.select_set(True)
        bpy.ops.wm.usd_export(filepath=str(out), selected_objects_only=True, export_animation=True)
        self.report({'INFO'}, f"Wrote {out}")
        return {'FINISHED'}


class CROWD_OT_clear(bpy.types.Operator):
    """Remove the plan curves and/or the baked crowd"""
    bl_idname = "crowd.clear"
    bl_label = "Clear"
    bl_options = {'REGISTER', 'UNDO'}
    what: EnumProperty(items=(('ALL', "All", ""), ('PLAN', "Plans", ""), ('BAKED', "Baked Crowd", "")))

    def execute(self, context):
        roles = ('PLAN', 'BAKED') if self.what == 'ALL' else (self.what,)
        removed = sum(crowd_objects.remove_role(role) for role in roles)
        if 'BAKED' in roles:
            context.scene.trace_pace.result_path = ""
            physics_outcome.clear(context.scene)
        self.report({'INFO'}, f"Removed {removed} objects")
        return {'FINISHED'}


CLASSES = (CROWD_OT_apply_result, CROWD_OT_export_usd, CROWD_OT_clear)
