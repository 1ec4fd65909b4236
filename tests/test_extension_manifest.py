"""The extension with Blender's own tool (validate, build), installed from its zip into an isolated user folder."""
import os
import subprocess
import sys
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BLENDER_EXT = next((Path(sys.prefix) / "lib").glob("python3.*/site-packages/bpy/*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
ALLOWED_TOP = {"__init__.py", "blender_manifest.toml", "operators", "panels", "trace_pace_addon", "assets",
               "README.md", "LICENSE", "LICENSE.txt", "COPYING"}

INSTALL = '''
import os, sys
import bpy
zip_path, module = sys.argv[1], "bl_ext.user_default.trace_pace"
assert bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True) == {'FINISHED'}
installed = os.path.join(os.environ["BLENDER_USER_RESOURCES"], "extensions", "user_default", "trace_pace")
assert os.path.isfile(os.path.join(installed, "trace_pace_addon", "worker.py")), os.listdir(installed)
assert not os.path.exists(os.path.join(installed, "tests"))

def ours():
    return sorted(n for n in dir(bpy.types) if n.startswith("CROWD_"))

def props():
    return [hasattr(bpy.types.Scene, "trace_pace"), hasattr(bpy.types.Object, "trace_pace"),
            hasattr(bpy.types.WindowManager, "trace_pace_job")]

KINDS = ("depsgraph_update_post", "save_pre", "save_post", "load_post")
def count_handlers():
    return {k: len(getattr(bpy.app.handlers, k)) for k in KINDS}
handlers = count_handlers()
assert module in bpy.context.preferences.addons and "CROWD_OT_animate" in ours() and all(props())
assert bpy.ops.crowd.add_agent() == {'FINISHED'}  # it works once installed: the engine runs from the zip's copy
agent = bpy.context.active_object
bpy.context.scene.cursor.location = (4.0, 0.0, 0.0)
bpy.ops.crowd.add_waypoint()
bpy.context.scene.trace_pace.duration = 2.0
assert bpy.ops.crowd.plan() == {'FINISHED'}
assert bpy.data.objects[agent.name + " plan"].data.splines[0].points[-1].co.x > 1.0
prefs = bpy.context.preferences.addons[module].preferences
assert hasattr(prefs, "python_path")
for _ in range(2):  # unregister / register twice leaves nothing behind
    bpy.ops.preferences.addon_disable(module=module)
    assert ours() == [] and not any(props()), (ours(), props())
    # ours: list selection + orphan cleanup (depsgraph), results beside the .blend (save), load reset
    assert count_handlers() == {k: n - {"depsgraph_update_post": 2}.get(k, 1) for k, n in handlers.items()}, \
        (count_handlers(), handlers)
    bpy.ops.preferences.addon_enable(module=module)
    assert "CROWD_OT_animate" in ours() and all(props())
    assert count_handlers() == handlers
bpy.ops.preferences.addon_disable(module=module)
assert ours() == [] and module not in bpy.context.preferences.addons
print("OK")
'''


def test_validate_build_install_enable_disable(tmp_path):
    out = subprocess.run([sys.executable, str(BLENDER_EXT), "validate", str(REPO)], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    dist = tmp_path / "dist"
    dist.mkdir()
    out = subprocess.run([sys.executable, str(BLENDER_EXT), "build", "--source-dir", str(REPO), "--output-dir", str(dist)],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    (zip_path,) = dist.glob("trace_pace-*.zip")
    names = zipfile.ZipFile(zip_path).namelist()
    top = {n.split("/")[0] for n in names}
    assert top <= ALLOWED_TOP, top - ALLOWED_TOP
    assert {"__init__.py", "operators", "panels", "trace_pace_addon"} <= top
    # the models the add-on uses, and none it cannot select (24 MB of evaluation models used to ship)
    assert {"assets/trace/trace.pt", "assets/trace/config.json", "assets/pace/tracker.pt", "assets/pace/value.pt",
            "assets/motion/motion_db.npz", "assets/CHECKSUMS.sha256"} <= set(names)
    assert not [n for n in names if n.startswith(("assets/trace/eth_ucy/", "assets/trace/mixed/", "assets/pace/student_run/"))
                or n in ("assets/pace/checkpoint.pt", "assets/pace/style.pt")]
    assert zip_path.stat().st_size < 12e6, zip_path.stat().st_size
    assert not any("__pycache__" in n or n.endswith(".pyc") for n in names)
    out = subprocess.run([sys.executable, str(BLENDER_EXT), "validate", str(zip_path)], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr

    script = tmp_path / "install.py"
    script.write_text(INSTALL)
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    out = subprocess.run([sys.executable, str(script), str(zip_path)], capture_output=True, text=True, env=env,
                         timeout=120, cwd=str(tmp_path))
    assert out.returncode == 0 and "OK" in out.stdout, out.stdout[-3000:] + out.stderr[-3000:]
