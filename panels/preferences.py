"""Add-on preferences: which Python runs the engine, optional TRACE weights and physics policy files, and
whether scenes may use files outside their folder (the worker's --allow-outside-files)."""
import bpy
from bpy.props import BoolProperty, StringProperty

ADDON_PACKAGE = __package__.rpartition(".")[0]  # the extension's own module, e.g. bl_ext.user_default.trace_pace


class CROWD_AddonPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_PACKAGE

    python_path: StringProperty(
        name="Engine Python", subtype='FILE_PATH',
        description="Python with the engine's dependencies (torch, rvo2, mujoco, ...). Empty: $TRACE_PACE_PYTHON, "
                    "else Blender's own Python if it has them")
    trace_weights: StringProperty(
        name="TRACE Weights", subtype='FILE_PATH',
        description="A TRACE .pt weights file. Empty: the model bundled in assets/trace")
    pace_policy: StringProperty(
        name="Physics Policy", subtype='FILE_PATH',
        description="A physics tracker policy .pt file (Motion: Physics). Empty: the one bundled in assets/pace")

    allow_outside_files: BoolProperty(
        name="Allow Files Outside the Scene's Folder",
        description="Let the engine read files a scene names outside the scene's own folder (terrain meshes, "
                    "heightfields). Off: such a scene is refused, naming the file")

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "python_path")
        layout.prop(self, "trace_weights")
        layout.prop(self, "pace_policy")
        layout.prop(self, "allow_outside_files")
        layout.operator("crowd.check_engine", icon='CHECKMARK')


def get(context):
    """These preferences, or None when the add-on runs without being enabled (e.g. imported by a script)."""
    addon = context.preferences.addons.get(ADDON_PACKAGE)
    return addon.preferences if addon is not None else None


CLASSES = (CROWD_AddonPreferences,)
