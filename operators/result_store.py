"""Engine results belong to the .blend that shows them: `<blend folder>/<blend name>.crowd/<uuid>.npz`.

A scene remembers its results by uuid only (`result_uid`: the baked crowd's, `plan_uid`: the current
plan's), so nothing is shared between files: two shots named alike live in different folders, and every
result has its own name. Before a file is first saved its results wait in a folder of this Blender
session; saving (and Save As, and Save Copy) copies what the scene uses beside the new .blend, and drops
results there that no scene of the saved file uses any more. Moving a .blend together with its `.crowd`
folder keeps them together.
"""
import os
import shutil
import tempfile
import uuid
from pathlib import Path

import bpy
from bpy.app.handlers import persistent

SUFFIX = ".crowd"
_SESSION = Path(tempfile.gettempdir()) / f"trace_pace_unsaved_{os.getpid()}_{uuid.uuid4().hex[:8]}"
_known = {}  # uid -> where this session last had it (a Save As from a file whose folder then moves)


def folder_for(blend_path: str = None) -> Path:
    """The results folder of a .blend (`shot.blend` -> `shot.crowd/` beside it), or this session's for an
    unsaved file."""
    blend_path = bpy.data.filepath if blend_path is None else blend_path
    if not blend_path:
        return _SESSION
    blend = Path(blend_path)
    return blend.with_name(blend.stem + SUFFIX)


def path_of(uid: str, blend_path: str = None):
    """The file of result `uid` for this .blend, or None when it is not there."""
    if not uid:
        return None
    for candidate in (folder_for(blend_path) / f"{uid}.npz", _known.get(uid)):
        if candidate is not None and Path(candidate).is_file():
            return Path(candidate)
    return None


def store(src: Path) -> str:
    """Move a finished result into this file's results folder under a new uuid; returns the uuid."""
    uid = uuid.uuid4().hex
    folder = folder_for()
    folder.mkdir(parents=True, exist_ok=True)
    dest = folder / f"{uid}.npz"
    shutil.move(str(src), dest)
    _known[uid] = dest
    return uid


def used_uids() -> set:
    uids = set()
    for scene in bpy.data.scenes:
        settings = scene.trace_pace
        uids.update(u for u in (settings.result_uid, settings.plan_uid) if u)
    return uids


@persistent
def _copy_beside(filepath, *_):
    """save_pre: put every result the file's scenes use beside the .blend being written."""
    if not filepath:
        return
    dest_folder = folder_for(filepath)
    for uid in used_uids():
        dest = dest_folder / f"{uid}.npz"
        if dest.is_file():
            continue
        src = path_of(uid)  # bpy.data.filepath is still the file's old name here
        if src is None:
            continue
        dest_folder.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dest)
        _known.setdefault(uid, dest)


@persistent
def _drop_unused(filepath, *_):
    """save_post: results of earlier runs that no scene of the saved file uses any more go."""
    if not filepath:
        return
    folder = folder_for(filepath)
    if not folder.is_dir():
        return
    used = used_uids()
    for path in folder.glob("*.npz"):
        if path.stem not in used:
            path.unlink(missing_ok=True)


def register():
    bpy.app.handlers.save_pre.append(_copy_beside)
    bpy.app.handlers.save_post.append(_drop_unused)


def unregister():
    for handlers, fn in ((bpy.app.handlers.save_pre, _copy_beside), (bpy.app.handlers.save_post, _drop_unused)):
        if fn in handlers:
            handlers.remove(fn)
