"""Turn a CrowdResult file into scene changes: plan curves always, baked rigs when it has motion.

The file goes into the .blend's results folder (result_store) under a new id; the scene keeps the ids of
the result its plan curves show (`plan_uid`) and of the one its rigs were baked from (`result_uid`), and
whether the bake still follows the plan (`bake_state`).
"""
from pathlib import Path

import bpy
import numpy as np

from ..trace_pace_addon.result import CrowdResult
from . import bake, crowd_objects, physics_outcome, result_store, scene_export


def _ground_heights(terrain, xy: np.ndarray, depsgraph) -> np.ndarray:
    """Terrain height under each (P, 2) point (0 where the terrain is missing)."""
    z = np.zeros(len(xy))
    if terrain is None:
        return z
    from mathutils import Vector
    ob_eval = terrain.evaluated_get(depsgraph)
    mw = terrain.matrix_world
    inv = mw.inverted()
    down = (inv.to_3x3() @ Vector((0.0, 0.0, -1.0))).normalized()
    for i, (x, y) in enumerate(xy):
        hit, loc, _, _ = ob_eval.ray_cast(inv @ Vector((x, y, 1e5)), down, distance=2e5)
        if hit:
            z[i] = (mw @ loc).z
    return z


def draw_plans(context, result: CrowdResult) -> list:
    """Replace the plan curves: one poly curve per agent in the "Crowd Plans" collection."""
    scene = context.scene
    crowd_objects.remove_role('PLAN')
    coll = crowd_objects.ensure_collection(scene, crowd_objects.PLANS_COLLECTION)
    depsgraph = context.evaluated_depsgraph_get()
    curves = []
    for agent_id, path in zip(result.agent_ids, result.plan_positions):
        cu = bpy.data.curves.new(f"{agent_id} plan", 'CURVE')
        cu.dimensions = '3D'
        spline = cu.splines.new('POLY')
        spline.points.add(len(path) - 1)
        z = _ground_heights(scene.trace_pace.terrain, path, depsgraph) + 0.02
        co = np.column_stack([path, z, np.ones(len(path))]).astype(np.float32)
        spline.points.foreach_set("co", co.ravel())
        ob = bpy.data.objects.new(f"{agent_id} plan", cu)
        ob.trace_pace.role = 'PLAN'
        ob.trace_pace.source = agent_id
        coll.objects.link(ob)
        curves.append(ob)
    return curves


def bake_arrays(result: CrowdResult) -> dict:
    """What `bake.bake_crowd` needs, from a result the worker prepared with --bodies."""
    m, b = result.motion, result.bodies
    data = {"agent_ids": result.agent_ids, "fps": m["fps"], "root_positions": m["root_positions"],
            "joint_quaternions": m["joint_quaternions"], "rest_joints": b.rest_joints,
            "body_shapes": m["body_shapes"]}
    if b.has_mesh:
        data.update(body_vertices=b.vertices, body_faces=b.faces, body_joint_indices=b.joint_indices,
                    body_joint_weights=b.joint_weights)
    return data


def has_bake(scene) -> bool:
    return any(ob.trace_pace.role == 'BAKED' for ob in scene.objects)


def forget_bake(scene) -> None:
    """The scene has no baked crowd any more (Clear, or Plan with 'remove the baked crowd')."""
    settings = scene.trace_pace
    settings.result_uid = settings.bake_fingerprint = ""
    settings.bake_state = 'NONE'
    physics_outcome.clear(scene)


def apply_result(context, path: str, move: bool = False, stale_bake: str = 'KEEP', only=None) -> CrowdResult:
    """Load and show/bake a result; it is kept with the .blend (moved there when `move`, else copied).
    Raises (before touching the scene) if the file is not usable.

    A result without motion (a Plan) leaves the baked crowd behind its plan: `stale_bake` 'KEEP' marks it
    out of date, 'REMOVE' deletes it. With `only` (agent ids; a result whose other agents kept the baked
    crowd's motion), only those agents' rigs are baked again.
    """
    result = CrowdResult.load(path)
    if result.has_motion and result.bodies is None:
        raise ValueError(f"{path}: has no bake data (the engine adds it with --bodies)")
    scene = context.scene
    settings = scene.trace_pace
    if move:
        uid = result_store.store(Path(path))
    else:
        copy = result_store.folder_for() / "incoming.npz"
        copy.parent.mkdir(parents=True, exist_ok=True)
        import shutil
        shutil.copy2(path, copy)
        uid = result_store.store(copy)
    draw_plans(context, result)
    settings.plan_uid = uid
    settings.plan_signature = settings.plan_agents = ""  # the engine operators set them for their own plans
    if result.has_motion:  # a new baked crowd: its physics outcome, or none (forgets the previous one)
        # rigs edited by hand since the bake stay edited, so the export must keep sampling the scene
        edited = only is not None and settings.bake_fingerprint != scene_export.fingerprint(scene)
        bake.bake_crowd(context, bake_arrays(result), only)
        physics_outcome.apply(scene, result)
        settings.result_uid = uid
        settings.bake_state = 'CURRENT'
        settings.bake_fingerprint = "edited by hand" if edited else scene_export.fingerprint(scene)
    elif has_bake(scene):
        if stale_bake == 'REMOVE':
            crowd_objects.remove_role('BAKED')
            forget_bake(scene)
        else:
            settings.bake_state = 'STALE'
    return result
