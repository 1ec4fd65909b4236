"""Operators (authoring, plan, animate, apply, export, clear) and the Blender-side conversion and baking."""
import bpy

from . import authoring, crowd_objects, jobs, properties, result_io, result_store, selection_sync

_MODULES = (authoring, jobs, result_io)


def register():
    properties.register()
    for module in _MODULES:
        for cls in module.CLASSES:
            bpy.utils.register_class(cls)
    result_io.register_menus()
    selection_sync.register()
    crowd_objects.register()
    result_store.register()


def unregister():
    result_store.unregister()
    crowd_objects.unregister()
    selection_sync.unregister()
    result_io.unregister_menus()
    for module in reversed(_MODULES):
        for cls in reversed(module.CLASSES):
            bpy.utils.unregister_class(cls)
    properties.unregister()
