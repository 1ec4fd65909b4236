"""Headless crowd job: open or build a scene, plan, animate, bake and export USD.

    blender --background scene.blend --python examples/batch.py -- --out crowd.usd
    python examples/batch.py -- --out crowd.usd [--blend scene.blend]      # bpy as a Python module

A scene without agents gets a demo crowd (two streams crossing between two boxes). Options:
--planner orca|trace, --motion kinematic|physics, --seed N, --duration S, --agents N (demo size),
--writer engine|blender (USD writer), --save OUT.blend (keep the baked scene),
--engine-python PATH (the Python that runs the engine; Blender's own normally lacks torch).
Exits non-zero with the add-on's message when something is wrong.
"""
import argparse
import importlib.util
import os
import sys
from pathlib import Path

import bpy

REPO = Path(__file__).resolve().parents[1]


def parse_args():
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    p = argparse.ArgumentParser(prog="batch.py", description="Plan, animate, bake and export a crowd headlessly")
    p.add_argument("--out", required=True, help="USD file to write (.usd, .usdc or .usda)")
    p.add_argument("--blend", help="open this .blend first (bpy-module runs; Blender opens its own argument)")
    p.add_argument("--planner", choices=("orca", "trace"))
    p.add_argument("--motion", choices=("kinematic", "physics"))
    p.add_argument("--seed", type=int)
    p.add_argument("--duration", type=float)
    p.add_argument("--agents", type=int, default=8, help="size of the demo crowd for a scene without agents")
    p.add_argument("--writer", choices=("engine", "blender"), default="engine")
    p.add_argument("--save", help="save the baked scene to this .blend")
    p.add_argument("--engine-python", help="Python with the engine's dependencies (default: the add-on "
                   "preference, else $TRACE_PACE_PYTHON, else this Python when it has them)")
    return p.parse_args(argv)


def ensure_addon():
    """The installed extension when enabled; else load it from the checkout this script belongs to."""
    if hasattr(bpy.types, "CROWD_OT_animate"):
        return
    import addon_utils
    for mod in addon_utils.modules():
        if mod.__name__.endswith(".trace_pace"):
            addon_utils.enable(mod.__name__, default_set=True)
            return
    spec = importlib.util.spec_from_file_location("trace_pace", REPO / "__init__.py",
                                                  submodule_search_locations=[str(REPO)])
    module = importlib.util.module_from_spec(spec)
    sys.modules["trace_pace"] = module
    spec.loader.exec_module(module)
    module.register()


def demo_crowd(count: int):
    """Two streams crossing a square between two boxes (obstacles) on a ground plane (terrain)."""
    scene = bpy.context.scene
    bpy.ops.mesh.primitive_plane_add(size=30.0, location=(0.0, 0.0, 0.0))
    scene.trace_pace.terrain = bpy.context.active_object
    boxes = bpy.data.collections.new("Obstacles")
    scene.collection.children.link(boxes)
    for x, y in ((-3.0, 3.5), (3.0, -3.5)):
        bpy.ops.mesh.primitive_cube_add(size=1.5, location=(x, y, 0.75))
        box = bpy.context.active_object
        for c in box.users_collection:
            c.objects.unlink(box)
        boxes.objects.link(box)
    scene.trace_pace.obstacles = boxes
    for i in range(count):
        east = i % 2 == 0
        lane = -2.0 + 1.3 * (i // 2)
        start, goal = ((-8.0, lane), (8.0, lane)) if east else ((lane, -8.0), (lane, 8.0))
        scene.cursor.location = (*start, 0.0)
        scene.cursor.rotation_euler = (0.0, 0.0, 0.0 if east else 1.5708)
        bpy.ops.crowd.add_agent()
        agent = bpy.context.active_object
        agent.trace_pace.speed = 1.1 + 0.05 * (i % 5)
        scene.cursor.location = (*goal, 0.0)
        bpy.ops.crowd.add_waypoint()
        bpy.context.view_layer.objects.active = agent


def main() -> int:
    args = parse_args()
    if args.engine_python:
        os.environ["TRACE_PACE_PYTHON"] = args.engine_python
    if args.blend:
        bpy.ops.wm.open_mainfile(filepath=args.blend)
    ensure_addon()
    scene = bpy.context.scene
    settings = scene.trace_pace
    for key in ("planner", "motion", "seed", "duration"):
        if getattr(args, key) is not None:
            setattr(settings, key, getattr(args, key))
    if not any(ob.trace_pace.role == 'AGENT' for ob in scene.objects):
        demo_crowd(args.agents)
    try:
        bpy.ops.crowd.plan()
        bpy.ops.crowd.animate()
        bpy.ops.crowd.export_usd(filepath=str(Path(args.out).resolve()), method=args.writer.upper())
    except RuntimeError as e:  # the operator's report, e.g. "Error: Agent 'Agent.003': ... inside an obstacle"
        print(f"batch.py: {str(e).strip()}", file=sys.stderr)
        return 1
    if args.save:
        bpy.ops.wm.save_as_mainfile(filepath=str(Path(args.save).resolve()))
    baked = sum(ob.type == 'ARMATURE' and ob.trace_pace.role == 'BAKED' for ob in scene.objects)
    print(f"batch.py: {baked} agents baked, frames {scene.frame_start}-{scene.frame_end}, wrote {args.out}")
    if settings.physics_status:
        print(f"batch.py: {settings.physics_status}")
    return 0


if __name__ == "__main__":
    code = main()
    if code:
        sys.exit(code)
