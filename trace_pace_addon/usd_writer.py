"""Write a crowd's motion as UsdSkel with pxr (usd-core): one SkelRoot per agent, or shared prototypes.

Layout (Z up, metres, time code = frame number: `frame_start` + k holds the motion's frame k, at
timeCodesPerSecond = framesPerSecond = the motion's fps):
  /Crowd/<agent>            SkelRoot
      Skel                  Skeleton: SMPL joint paths, bind = rest pose in world, rest = joint-local
      Skel/Anim             SkelAnimation: per-frame joint translations, rotations, scales
      Body                  Mesh skinned to Skel (2 influences per vertex; 4 for SMPL bodies)
With ``instanced=True`` each distinct body becomes one class prim /Prototypes/Body_<k> (skeleton + mesh),
every agent is an instanceable SkelRoot referencing it, bound to its own /Crowd/Animations/<agent>.

Joint frames are the engine's (see motion/skeleton.py): every rest frame is the Y-up -> Z-up rotation,
so local rotations are exactly ``joint_quaternions`` and the root's translation is the pelvis position.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Tf, Usd, UsdGeom, UsdSkel, Vt

from .motion.body import BodyShape, body_mesh, rest_joint_positions
from .motion.skeleton import JOINT_NAMES, PARENTS, Y_UP_TO_Z_UP, quat_conj, quat_rotate, quat_to_matrix


def joint_paths() -> list[str]:
    paths = []
    for j, name in enumerate(JOINT_NAMES):
        paths.append(name if PARENTS[j] < 0 else f"{paths[PARENTS[j]]}/{name}")
    return paths


def _usd_matrices(rotations_wxyz: np.ndarray, translations: np.ndarray) -> Vt.Matrix4dArray:
    """USD uses row vectors: the upper 3x3 is R transposed, the last row the translation."""
    m = np.zeros(rotations_wxyz.shape[:-1] + (4, 4))
    m[..., :3, :3] = np.swapaxes(quat_to_matrix(rotations_wxyz), -1, -2)
    m[..., 3, :3] = translations
    m[..., 3, 3] = 1.0
    return Vt.Matrix4dArray.FromNumpy(m)


def _local_translations(rest: np.ndarray) -> np.ndarray:
    """Each joint's rest offset in its parent's frame (pelvis: its rest position)."""
    offsets = rest - rest[np.maximum(PARENTS, 0)]
    local = quat_rotate(quat_conj(Y_UP_TO_Z_UP), offsets)
    local[0] = rest[0]
    return local


def _check_mesh(vertices, faces):
    area = np.linalg.norm(np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                                   vertices[faces[:, 2]] - vertices[faces[:, 0]]), axis=1)
    if np.any(area < 1e-10) or np.any(faces[:, 0] == faces[:, 1]) or np.any(faces[:, 1] == faces[:, 2]):
        raise ValueError("body mesh has degenerate faces (Blender's USD importer crashes on them)")


def _define_body(stage, root_path: Sdf.Path, shape: BodyShape, paths: list[str]) -> UsdSkel.Skeleton:
    rest = rest_joint_positions(shape)
    skel = UsdSkel.Skeleton.Define(stage, root_path.AppendChild("Skel"))
    skel.CreateJointsAttr(paths)
    skel.CreateJointNamesAttr(list(JOINT_NAMES))
    frame = np.broadcast_to(Y_UP_TO_Z_UP, (len(paths), 4))
    skel.CreateBindTransformsAttr(_usd_matrices(frame, rest))
    identity = np.tile([1.0, 0.0, 0.0, 0.0], (len(paths), 1))
    identity[0] = Y_UP_TO_Z_UP
    skel.CreateRestTransformsAttr(_usd_matrices(identity, _local_translations(rest)))

    vertices, faces, indices, weights = body_mesh(shape)
    _check_mesh(vertices, faces)
    mesh = UsdGeom.Mesh.Define(stage, root_path.AppendChild("Body"))
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(vertices.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.reshape(-1).astype(np.int32)))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    lo, hi = vertices.min(0), vertices.max(0)
    mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*lo), Gf.Vec3f(*hi)]))
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
    k = indices.shape[1]
    binding.CreateJointIndicesPrimvar(False, k).Set(Vt.IntArray.FromNumpy(indices.reshape(-1).astype(np.int32)))
    binding.CreateJointWeightsPrimvar(False, k).Set(Vt.FloatArray.FromNumpy(weights.reshape(-1).astype(np.float32)))
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    return skel


def _write_animation(stage, anim_path: Sdf.Path, paths, rest, root_positions, quats, frame_start=0):
    anim = UsdSkel.Animation.Define(stage, anim_path)
    anim.CreateJointsAttr(paths)
    local = _local_translations(rest).astype(np.float32)
    translations = anim.CreateTranslationsAttr()
    rotations = anim.CreateRotationsAttr()
    anim.CreateScalesAttr(Vt.Vec3hArray.FromNumpy(np.ones((len(paths), 3), dtype=np.float16)))
    xyzw = np.roll(quats, -1, axis=-1).astype(np.float32)  # Gf quaternions store (x, y, z, w)
    frames = np.repeat(local[None], len(root_positions), axis=0)
    frames[:, 0] = root_positions
    # Time samples straight into the layer: about twice as fast as UsdAttribute.Set per frame.
    layer = stage.GetEditTarget().GetLayer()
    with Sdf.ChangeBlock():
        for f in range(len(root_positions)):
            layer.SetTimeSample(translations.GetPath(), frame_start + f, Vt.Vec3fArray.FromNumpy(frames[f]))
            layer.SetTimeSample(rotations.GetPath(), frame_start + f, Vt.QuatfArray.FromNumpy(xyzw[f]))
    return anim


def _prim_names(agent_ids):
    names, seen = [], set()
    for agent in agent_ids:
        name = Tf.MakeValidIdentifier(str(agent))
        while name in seen:
            name += "_"
        seen.add(name)
        names.append(name)
    return names


def write_crowd_usd(path, motion: dict, agent_ids: list[str], instanced: bool = False, progress=None,
                    bodies=None, frame_start: int = 0) -> None:
    """Write ``motion`` (the keys of kinematic.animate) to a .usd/.usda/.usdc file.

    Frame k of the motion is written at time code ``frame_start + k`` (a Blender scene's first frame: 1, or
    1001 in a shot that starts there); the stage's rate is ``motion["fps"]``.

    ``bodies`` (one per agent, e.g. smpl_model.SmplBody) replaces the BodyShapes in motion["body_shapes"].
    """
    root_positions = np.asarray(motion["root_positions"], dtype=np.float32)
    quats = np.asarray(motion["joint_quaternions"], dtype=np.float32)
    shapes = np.asarray(motion["body_shapes"], dtype=float)
    fps = float(motion["fps"])
    n, frames = root_positions.shape[:2]
    if len(agent_ids) != n:
        raise ValueError(f"{len(agent_ids)} agent ids for {n} agents")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(fps)
    stage.SetFramesPerSecond(fps)
    frame_start = int(frame_start)
    stage.SetStartTimeCode(frame_start)
    stage.SetEndTimeCode(frame_start + frames - 1)
    crowd = UsdGeom.Xform.Define(stage, "/Crowd")
    stage.SetDefaultPrim(crowd.GetPrim())
    paths = joint_paths()
    names = _prim_names(agent_ids)

    if bodies is None:
        bodies = [BodyShape.from_array(row) for row in shapes]
    if len(bodies) != n:
        raise ValueError(f"{len(bodies)} bodies for {n} agents")
    # Agents with equal bodies share one prototype (instanced) and one mesh computation.
    body_key = [(type(b).__name__, id(getattr(b, "model", None)), tuple(b.to_array())) for b in bodies]
    first_of_key = {}
    for i, key in enumerate(body_key):
        first_of_key.setdefault(key, i)
    prototypes = {}
    if instanced:
        for k, (key, i) in enumerate(first_of_key.items()):
            proto_path = Sdf.Path(f"/Prototypes/Body_{k}")
            UsdSkel.Root.Define(stage, proto_path)
            _define_body(stage, proto_path, bodies[i], paths)
            stage.GetPrimAtPath(proto_path).SetSpecifier(Sdf.SpecifierClass)
            stage.GetPrimAtPath("/Prototypes").SetSpecifier(Sdf.SpecifierClass)
            prototypes[key] = proto_path

    for i, name in enumerate(names):
        shape = bodies[i]
        rest = rest_joint_positions(shape)
        agent_path = Sdf.Path(f"/Crowd/{name}")
        skel_root = UsdSkel.Root.Define(stage, agent_path)
        if instanced:
            prim = skel_root.GetPrim()
            prim.GetReferences().AddInternalReference(prototypes[body_key[i]])
            prim.SetInstanceable(True)
            anim = _write_animation(stage, Sdf.Path(f"/Crowd/Animations/{name}"), paths, rest,
                                    root_positions[i], quats[i], frame_start)
            UsdSkel.BindingAPI.Apply(prim).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
        else:
            skel = _define_body(stage, agent_path, shape, paths)
            anim = _write_animation(stage, skel.GetPath().AppendChild("Anim"), paths, rest,
                                    root_positions[i], quats[i], frame_start)
            UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
        if progress is not None:
            progress.report((i + 1) / n, f"USD: agent {i + 1}/{n}")
    stage.GetRootLayer().Save()
