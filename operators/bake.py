"""Bake crowd motion onto SMPL-rigged armatures with skinned bodies, in the "Crowd" collection.

Keys go in with the fast path (keyframe_points.add + foreach_set): about a hundred times faster than
keyframe_insert for a crowd. Bodies share one topology, so one template mesh with its vertex groups
is made once and copied per agent with that agent's vertex positions.
"""
import bpy
import numpy as np

from ..trace_pace_addon.frames import resample
from ..trace_pace_addon.motion.skeleton import JOINT_NAMES, Y_UP_TO_Z_UP, quat_conj, quat_mul
from . import action_shim, crowd_objects, scene_export, smpl_rig

_LINEAR = bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items["LINEAR"].value


def scene_fps(scene) -> float:
    return scene.render.fps / scene.render.fps_base


def bone_channels(root: np.ndarray, quats: np.ndarray, rest_joints: np.ndarray) -> np.ndarray:
    """Per agent the 99 key channels (N, 3 + 24*4, F): pelvis location, then every bone's quaternion.

    The pelvis bone's rest frame is Y_UP_TO_Z_UP, so its world offset d keys as (dx, dz, -dy) and its
    world orientation as SMPL's global orient; other joints are already bone-local.
    """
    d = root - rest_joints[:, None, 0, :]
    loc = np.stack([d[..., 0], d[..., 2], -d[..., 1]], axis=-1)
    q = np.array(quats, dtype=np.float64, copy=True)
    q[:, :, 0] = quat_mul(quat_conj(Y_UP_TO_Z_UP), q[:, :, 0])
    # Keep consecutive keys on the same hemisphere so F-curve interpolation takes the short way.
    flips = np.cumsum(np.sum(q[:, 1:] * q[:, :-1], axis=-1) < 0, axis=1) % 2 == 1
    q[:, 1:][flips] *= -1
    n, f = root.shape[:2]
    return np.concatenate([loc.transpose(0, 2, 1), q.reshape(n, f, -1).transpose(0, 2, 1)], axis=1)


def _key_channels(rig, channels: np.ndarray, frame_start: int, action_name: str) -> None:
    fcurves = action_shim.new_object_action(rig, action_name)
    frames = np.arange(frame_start, frame_start + channels.shape[1], dtype=np.float32)
    co = np.empty((channels.shape[1], 2), dtype=np.float32)
    co[:, 0] = frames
    interp = np.full(channels.shape[1], _LINEAR, dtype=np.int32)
    targets = [('pose.bones["pelvis"].location', i, "pelvis") for i in range(3)]
    targets += [(f'pose.bones["{name}"].rotation_quaternion', i, name) for name in JOINT_NAMES for i in range(4)]
    for (path, index, group), values in zip(targets, channels):
        fc = action_shim.new_fcurve(fcurves, path, index, group)
        fc.keyframe_points.add(len(frames))
        co[:, 1] = values
        fc.keyframe_points.foreach_set("co", co.ravel())
        fc.keyframe_points.foreach_set("interpolation", interp)
        fc.update()


def _template_mesh(faces, joint_indices, joint_weights, vertices) -> tuple:
    """A mesh object holding the shared topology and per-joint vertex groups (batched by weight)."""
    me = bpy.data.meshes.new("crowd_body_template")
    me.from_pydata(vertices.tolist(), [], faces.tolist())
    ob = bpy.data.objects.new("crowd_body_template", me)
    groups = [ob.vertex_groups.new(name=name) for name in JOINT_NAMES]
    for k in range(joint_indices.shape[1]):
        pairs = np.stack([joint_indices[:, k], np.round(joint_weights[:, k], 4)], axis=1)
        keep = pairs[:, 1] > 0
        uniq, inverse = np.unique(pairs[keep], axis=0, return_inverse=True)
        verts = np.nonzero(keep)[0]
        for u, (joint, weight) in enumerate(uniq):
            groups[int(joint)].add(verts[inverse.ravel() == u].tolist(), float(weight), 'ADD')
    return ob, me


def bake_crowd(context, data: dict, only=None) -> list:
    """Replace the baked crowd with one rig + body per agent. `data` holds the arrays of `bake_arrays`.
    With `only` (agent ids), only those agents' rigs and bodies are replaced; the others stay as they are
    (with any hand edits).

    Returns the new armature objects.
    """
    scene = context.scene
    crowd_objects.remove_role('BAKED', only)
    coll = crowd_objects.ensure_collection(scene, crowd_objects.CROWD_COLLECTION)
    crowd_objects.make_visible(context.view_layer, coll)
    ids = list(data["agent_ids"])
    todo = [i for i, agent_id in enumerate(ids) if only is None or agent_id in only]
    rest = np.asarray(data["rest_joints"], dtype=np.float64)[todo]
    root, quats = resample(np.asarray(data["root_positions"], dtype=np.float64)[todo],
                           np.asarray(data["joint_quaternions"], dtype=np.float64)[todo],
                           float(data["fps"]), scene_fps(scene))
    rigs = []
    shapes = data.get("body_shapes")
    for i in todo:
        agent_id = ids[i]
        rig = bpy.data.objects.new(f"{agent_id} rig", bpy.data.armatures.new(f"{agent_id} rig"))
        rig.trace_pace.role = 'BAKED'
        rig.trace_pace.source = agent_id
        if shapes is not None:  # the export writes this agent's body from it
            rig[scene_export.BODY_SHAPE] = [float(v) for v in shapes[i]]
        crowd_objects.tag_owned(rig.data)
        coll.objects.link(rig)
        rigs.append(rig)
    smpl_rig.build_armatures(context, rigs, rest)

    body_vertices = data.get("body_vertices")
    if body_vertices is not None:
        template, template_mesh = _template_mesh(data["body_faces"], data["body_joint_indices"],
                                                 data["body_joint_weights"], body_vertices[todo[0]])
        for rig, verts in zip(rigs, np.asarray(body_vertices)[todo]):
            me = template_mesh.copy()
            me.name = f"{rig.trace_pace.source} body"
            me.vertices.foreach_set("co", np.asarray(verts, dtype=np.float32).ravel())
            me.update()
            body = bpy.data.objects.new(me.name, me)
            body.trace_pace.role = 'BAKED'
            body.trace_pace.source = rig.trace_pace.source
            body.parent = rig
            body.modifiers.new("Armature", 'ARMATURE').object = rig
            crowd_objects.tag_owned(me)
            coll.objects.link(body)
        bpy.data.batch_remove([template, template_mesh])

    channels = bone_channels(root, quats, rest)
    frame_start = scene.frame_start
    for i, rig in enumerate(rigs):
        _key_channels(rig, channels[i], frame_start, f"{rig.trace_pace.source} motion")
        crowd_objects.tag_owned(rig.animation_data.action)
    scene.frame_end = frame_start + channels.shape[2] - 1
    return rigs
