"""The baked crowd as the scene holds it: rigs, their actions and every edit, read back into engine arrays.

Export writes what the artist sees: the baked armatures that are still in the scene, under their current
names, posed as Blender evaluates them on every frame of the scene's range (hand-keyed bones, moved or
rotated rigs, constraints), at the scene's frame rate. `fingerprint` summarises the baked rigs, their
keys and the frame range; while it equals the one taken right after the bake, nothing was edited and the
engine result the bake came from gives the same frames faster.
"""
import hashlib

import bpy
import numpy as np

from ..trace_pace_addon.motion.skeleton import JOINT_NAMES, PARENTS
from ..trace_pace_addon.result import CrowdResult
from . import action_shim, result_store

BODY_SHAPE = "crowd_body_shape"  # rig custom property: the engine's BodyShape values of its agent
RIG_SUFFIX = " rig"


class ExportError(ValueError):
    """Something in the scene keeps it from being exported; the message names it."""


def scene_fps(scene) -> float:
    return scene.render.fps / scene.render.fps_base


def baked_rigs(scene) -> list:
    """The baked armatures in the scene, by name."""
    return sorted((ob for ob in scene.objects if ob.type == 'ARMATURE' and ob.trace_pace.role == 'BAKED'),
                  key=lambda ob: ob.name)


def agent_name(rig) -> str:
    """The USD name of a rig's agent: its object name without " rig" (the bake's "Agent.001 rig" -> "Agent.001")."""
    name = rig.name
    return name[:-len(RIG_SUFFIX)] if name.endswith(RIG_SUFFIX) and len(name) > len(RIG_SUFFIX) else name


def fingerprint(scene) -> str:
    """A digest of the frame range and rate and of every baked rig: name, agent, transform, rest bones,
    constraints, NLA, and each F-curve's keys."""
    h = hashlib.sha1()
    h.update(repr((scene.render.fps, scene.render.fps_base, scene.frame_start, scene.frame_end)).encode())
    for rig in baked_rigs(scene):
        h.update(repr((rig.name, rig.trace_pace.source, rig.parent is not None, len(rig.constraints),
                       sum(len(pb.constraints) for pb in rig.pose.bones), [b.name for b in rig.data.bones])).encode())
        # matrix_basis too: a moved rig's matrix_world changes only once the depsgraph has evaluated it
        h.update(np.array(rig.matrix_world, dtype=np.float64).tobytes() + np.array(rig.matrix_basis).tobytes())
        heads = np.empty(len(rig.data.bones) * 3, dtype=np.float32)
        rig.data.bones.foreach_get("head_local", heads)
        h.update(heads.tobytes())
        ad = rig.animation_data
        if ad is not None:
            h.update(repr((ad.action.name if ad.action else None, len(ad.nla_tracks), len(ad.drivers))).encode())
        for fc in action_shim.object_fcurves(rig):
            h.update(repr((fc.data_path, fc.array_index, fc.mute, len(fc.modifiers))).encode())
            co = np.empty(len(fc.keyframe_points) * 2, dtype=np.float32)
            fc.keyframe_points.foreach_get("co", co)
            interp = np.empty(len(fc.keyframe_points), dtype=np.int32)
            fc.keyframe_points.foreach_get("interpolation", interp)
            h.update(co.tobytes() + interp.tobytes())
    return h.hexdigest()


def _body_shape(rig, stored: dict) -> np.ndarray:
    if BODY_SHAPE in rig:
        return np.asarray(rig[BODY_SHAPE], dtype=np.float64)
    if rig.trace_pace.source in stored:
        return stored[rig.trace_pace.source]
    raise ExportError(f"Rig '{rig.name}' does not say which body it has (baked by an older version of the "
                      "add-on): press Animate again")


def sample_scene(context, rigs: list) -> CrowdResult:
    """Every rig's evaluated pose on every frame of the scene's range, as a CrowdResult with motion at the
    scene's frame rate (agent ids = `agent_name`)."""
    scene = context.scene
    if not rigs:
        raise ExportError("Nothing to export: the scene has no baked crowd (press Animate, or Apply File)")
    for rig in rigs:
        missing = [name for name in JOINT_NAMES if name not in rig.pose.bones]
        if missing:
            raise ExportError(f"Rig '{rig.name}' has no bone '{missing[0]}' (the 24 SMPL bones keep their names)")
    stored = {}
    if any(BODY_SHAPE not in rig for rig in rigs):
        path = result_store.path_of(scene.trace_pace.result_uid)
        if path is not None:
            res = CrowdResult.load(path)
            if res.has_motion:
                stored = dict(zip(res.agent_ids, np.asarray(res.motion["body_shapes"], dtype=np.float64)))
    shapes = np.stack([_body_shape(rig, stored) for rig in rigs])
    frames = range(scene.frame_start, scene.frame_end + 1)
    n, f = len(rigs), len(frames)
    joints = np.zeros((n, f, 24, 3))
    quats = np.zeros((n, f, 24, 4))
    # Skinned bodies are not exported from here (the writer skins the agent's body itself): skip deforming them.
    muted = [m for ob in scene.objects for m in ob.modifiers
             if m.type == 'ARMATURE' and m.object in rigs and m.show_viewport]
    current = scene.frame_current
    try:
        for m in muted:
            m.show_viewport = False
        for k, frame in enumerate(frames):
            scene.frame_set(frame)
            for i, rig in enumerate(rigs):
                mw = rig.matrix_world
                bones = rig.pose.bones
                world = []
                for j, name in enumerate(JOINT_NAMES):
                    m = mw @ bones[name].matrix
                    joints[i, k, j] = m.translation
                    g = m.to_3x3().normalized().to_quaternion()
                    world.append(g)
                    local = g if PARENTS[j] < 0 else world[PARENTS[j]].conjugated() @ g
                    quats[i, k, j] = local
    finally:
        for m in muted:
            m.show_viewport = True
        scene.frame_set(current)
    names, seen = [], set()
    for rig in rigs:
        name = agent_name(rig)
        while name in seen:
            name += "_"
        seen.add(name)
        names.append(name)
    root = joints[:, :, 0]
    fps = scene_fps(scene)
    motion = {"fps": fps, "joint_names": list(JOINT_NAMES), "root_positions": root, "joint_quaternions": quats,
              "joint_positions": joints, "body_shapes": shapes}
    return CrowdResult(agent_ids=names, plan_dt=1.0 / fps, plan_positions=root[..., :2],
                       plan_headings=np.zeros((n, f)), motion=motion)
