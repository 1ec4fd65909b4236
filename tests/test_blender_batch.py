"""examples/batch.py, the documented headless job, run with bpy as a module."""
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _batch(tmp_path, *args):
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    env.pop("TRACE_PACE_PYTHON", None)
    return subprocess.run([sys.executable, str(REPO / "examples" / "batch.py"), "--", *map(str, args)],
                          capture_output=True, text=True, env=env, cwd=str(tmp_path), timeout=180)


def test_batch_builds_plans_animates_exports_then_reopens(tmp_path):
    out = _batch(tmp_path, "--out", "crowd.usdc", "--agents", "4", "--duration", "4", "--save", "baked.blend")
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "4 agents baked" in out.stdout
    from pxr import Usd, UsdSkel
    stage = Usd.Stage.Open(str(tmp_path / "crowd.usdc"))
    assert len([p for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton)]) == 4

    # Re-open the saved scene (agents, waypoints, settings saved in the .blend), plan again, Blender's writer.
    out = _batch(tmp_path, "--blend", tmp_path / "baked.blend", "--out", "again.usdc", "--writer", "blender",
                 "--seed", "5", "--engine-python", sys.executable)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "4 agents baked" in out.stdout and (tmp_path / "again.usdc").stat().st_size > 10000

    out = _batch(tmp_path, "--out", "bad.abc", "--agents", "2", "--duration", "1")
    assert out.returncode == 1 and "must end in .usd" in out.stderr, out.stderr[-2000:]


def test_batch_physics_motion_bakes_exports_and_prints_the_outcome(tmp_path):
    out = _batch(tmp_path, "--out", "crowd.usdc", "--agents", "2", "--duration", "2", "--motion", "physics")
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "2 agents baked" in out.stdout and "batch.py: physics: " in out.stdout and " of 2 fell" in out.stdout
    from pxr import Usd, UsdSkel
    stage = Usd.Stage.Open(str(tmp_path / "crowd.usdc"))
    assert len([p for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton)]) == 2
