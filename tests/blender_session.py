"""Run bpy code in a fresh Python process with the add-on enabled from this checkout.

bpy state leaks between uses in one process, so each test hands a script to its own interpreter. The
user folder is a temporary one (BLENDER_USER_RESOURCES, set before bpy is imported) whose
extension repository links to the repository root, so the add-on loads exactly as an installed
extension: `bl_ext.user_default.trace_pace`.
"""
import os
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MODULE = "bl_ext.user_default.trace_pace"

PRELUDE = f'''
import os, sys
from pathlib import Path
user = Path(os.environ["BLENDER_USER_RESOURCES"])
repo_dir = user / "extensions" / "user_default"
repo_dir.mkdir(parents=True, exist_ok=True)
if not (repo_dir / "trace_pace").exists():
    (repo_dir / "trace_pace").symlink_to({str(REPO)!r})
import bpy
assert bpy.ops.preferences.addon_enable(module={MODULE!r}) == {{'FINISHED'}}
import numpy as np


def expect_error(op, *words, **kwargs):
    """Run an operator that must fail with a report containing every word; return the message."""
    try:
        op(**kwargs)
    except RuntimeError as e:
        msg = str(e)
        for w in words:
            assert w in msg, f"{{w!r}} not in {{msg!r}}"
        return msg
    raise AssertionError(f"{{op}} did not fail (expected {{words}})")


def agent(x, y, heading=0.0, goal=None):
    """Add an agent at (x, y) with the add-on's operator, with one waypoint at goal; return it."""
    scene = bpy.context.scene
    scene.cursor.location = (x, y, 0.0)
    scene.cursor.rotation_euler = (0.0, 0.0, heading)
    bpy.ops.crowd.add_agent()
    ob = bpy.context.active_object
    if goal is not None:
        scene.cursor.location = (goal[0], goal[1], 0.0)
        bpy.ops.crowd.add_waypoint()
        bpy.context.view_layer.objects.active = ob
    return ob


def stored(uid_prop="result_uid"):
    """The file of the scene's baked result (or, with "plan_uid", of its current plan); None when missing."""
    from bl_ext.user_default.trace_pace.operators import result_store
    return result_store.path_of(getattr(bpy.context.scene.trace_pace, uid_prop))


def snapshot():
    """Names of all objects, meshes, armatures, actions and curves: to check that nothing changed."""
    return {{k: sorted(x.name for x in getattr(bpy.data, k))
            for k in ("objects", "meshes", "armatures", "actions", "curves", "collections")}}
'''


def run_bpy(script: str, tmp_path: Path, timeout: float = 120, env: dict | None = None) -> str:
    """Run PRELUDE + script with bpy; fail the test with the script's output if it fails. Returns stdout."""
    path = Path(tmp_path) / "bpy_script.py"
    path.write_text(PRELUDE + "\n" + textwrap.dedent(script))
    full_env = dict(os.environ, BLENDER_USER_RESOURCES=str(Path(tmp_path) / "blender_user"))
    full_env.pop("TRACE_PACE_PYTHON", None)
    full_env.update(env or {})
    proc = subprocess.run([sys.executable, str(path)], capture_output=True, text=True, timeout=timeout,
                          cwd=str(tmp_path), env=full_env)
    if proc.returncode != 0:
        raise AssertionError(f"bpy script failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-6000:]}")
    return proc.stdout


# For run_bpy scripts: one agent, and the worker replaced by a recorder of its command line (`seen`)
CAPTURE = '''
from bl_ext.user_default.trace_pace.operators import jobs, worker_client
from bl_ext.user_default.trace_pace.trace_pace_addon import cli, worker
settings = bpy.context.scene.trace_pace
bpy.data.objects.remove(bpy.data.objects["Cube"])
prefs = bpy.context.preferences.addons["bl_ext.user_default.trace_pace"].preferences
prefs.python_path = sys.executable
agent(-3.0, 0.0, goal=(3.0, 0.0))
seen = []

class Capture:  # stands in for the worker process: records its arguments
    def __init__(self, python, args, folder):
        seen.append([str(a) for a in args])

worker_client.WorkerJob = Capture
'''

