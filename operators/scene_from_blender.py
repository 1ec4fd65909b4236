"""Read the Blender scene into a CrowdScene dict (plain JSON data) for the engine.

Only cheap checks happen here (no agents, a group of one, agents or waypoints off the terrain); the
engine validates the rest and its messages name fields such as `obstacles[2]`, which `names` maps
back to Blender objects. Uses bpy, mathutils and numpy only: Blender's Python has no shapely.
"""
import math
import re
from pathlib import Path

import numpy as np
from mathutils import Vector

from . import crowd_objects


class BlenderSceneError(ValueError):
    """A problem in the Blender scene; the message names the object."""


def world_mesh(ob, depsgraph) -> np.ndarray:
    """(V, 3) evaluated vertex positions in world space."""
    ob_eval = ob.evaluated_get(depsgraph)
    me = ob_eval.to_mesh()
    try:
        co = np.empty(len(me.vertices) * 3, dtype=np.float64)
        me.vertices.foreach_get("co", co)
        me.calc_loop_triangles()
        tris = np.empty(len(me.loop_triangles) * 3, dtype=np.int64)
        me.loop_triangles.foreach_get("vertices", tris)
    finally:
        ob_eval.to_mesh_clear()
    m = np.array(ob.matrix_world)
    return co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3], tris.reshape(-1, 3)


def convex_hull_2d(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull of (P, 2) points (Andrew's monotone chain)."""
    pts = np.unique(np.round(points, 6), axis=0)
    if len(pts) < 3:
        return pts

    def half(seq):
        out = []
        for p in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(pts[::-1])
    return np.array(lower[:-1] + upper[:-1])


def heading_of(ob) -> float:
    """Heading (0 = +X, counter-clockwise) of the object's local X axis seen from above."""
    m = ob.matrix_world
    return math.atan2(m[1][0], m[0][0])


def _terrain_file(ob, depsgraph, folder: Path) -> Path:
    verts, tris = world_mesh(ob, depsgraph)
    if len(tris) == 0:
        raise BlenderSceneError(f"Terrain '{ob.name}' has no faces")
    path = folder / "terrain.obj"
    with open(path, "w") as f:
        f.write(f"# terrain from Blender object {ob.name}\n")
        np.savetxt(f, verts, fmt="v %.6f %.6f %.6f")
        np.savetxt(f, tris + 1, fmt="f %d %d %d")
    return path


def _on_terrain(terrain, depsgraph, xy) -> bool:
    """Whether a vertical line through xy meets the terrain mesh."""
    ob_eval = terrain.evaluated_get(depsgraph)
    inv = terrain.matrix_world.inverted()
    top = inv @ Vector((xy[0], xy[1], 1e5))
    down = (inv.to_3x3() @ Vector((0.0, 0.0, -1.0))).normalized()
    hit = ob_eval.ray_cast(top, down, distance=2e5)[0]
    return hit


def read_scene(context, folder: Path) -> tuple[dict, dict]:
    """The scene as a CrowdScene dict, and names: engine field ('agents[3]', 'obstacles[1]', ...) -> object.

    `folder` receives side files the scene refers to (the terrain mesh).
    """
    scene = context.scene
    settings = scene.trace_pace
    depsgraph = context.evaluated_depsgraph_get()
    agent_obs = crowd_objects.agents(scene)
    if not agent_obs:
        raise BlenderSceneError("No agents in the scene: add one with Add Agent (Crowd tab)")
    agent_set = set(agent_obs)
    waypoints: dict = {}
    for ob in scene.objects:
        tp = ob.trace_pace
        if tp.role == 'WAYPOINT' and tp.agent in agent_set:
            waypoints.setdefault(tp.agent.name, []).append(ob)

    names: dict = {}
    agents, groups = [], {}
    for i, ob in enumerate(agent_obs):
        tp = ob.trace_pace
        loc = ob.matrix_world.translation
        names[f"agents[{i}]"] = ob.name
        wps = []
        for k, wp in enumerate(sorted(waypoints.get(ob.name, []), key=lambda w: (w.trace_pace.order, w.name))):
            p = wp.matrix_world.translation
            wps.append({"position": [p.x, p.y], "time": wp.trace_pace.time if wp.trace_pace.use_time else None})
            names[f"agents[{i}].waypoints[{k}]"] = wp.name
        agents.append({"id": ob.name, "position": [loc.x, loc.y], "heading": heading_of(ob), "speed": tp.speed,
                       "waypoints": wps, "body": {"height": tp.height, "gender": tp.gender, "radius": tp.radius}})
        if tp.group.strip():
            groups.setdefault(tp.group.strip(), []).append(ob.name)
    for name, members in groups.items():
        if len(members) < 2:
            raise BlenderSceneError(f"Agent '{members[0]}': group '{name}' has only one member "
                                    "(a social group needs two or more)")

    obstacles = []
    if settings.obstacles is not None:
        for ob in sorted(settings.obstacles.all_objects, key=lambda o: o.name):
            if ob.type != 'MESH':
                continue
            verts, _ = world_mesh(ob, depsgraph)
            hull = convex_hull_2d(verts[:, :2]) if len(verts) else verts
            if len(hull) < 3:
                raise BlenderSceneError(f"Obstacle '{ob.name}' has no footprint (flat or empty mesh seen from above)")
            height = float(np.ptp(verts[:, 2]))
            if height < 0.01:  # was silently made 1 cm tall: a floor or a decal, not something to walk around
                raise BlenderSceneError(f"Obstacle '{ob.name}' is flat (no height): give it height, or take it "
                                        "out of the Obstacles collection (a ground belongs in Terrain)")
            names[f"obstacles[{len(obstacles)}]"] = ob.name
            obstacles.append({"polygon": hull.tolist(), "height": height})

    walkable = []
    if settings.walkable is not None:
        ob = settings.walkable
        if ob.type != 'MESH':
            raise BlenderSceneError(f"Walkable area '{ob.name}' is not a mesh")
        verts, tris = world_mesh(ob, depsgraph)
        for tri in tris:
            p = verts[tri, :2]
            area = 0.5 * abs((p[1, 0] - p[0, 0]) * (p[2, 1] - p[0, 1]) - (p[1, 1] - p[0, 1]) * (p[2, 0] - p[0, 0]))
            if area > 1e-6:
                names[f"walkable[{len(walkable)}]"] = ob.name
                walkable.append(p.tolist())
        if not walkable:
            raise BlenderSceneError(f"Walkable area '{ob.name}' has no faces seen from above")

    terrain = None
    if settings.terrain is not None:
        ob = settings.terrain
        if ob.type != 'MESH':
            raise BlenderSceneError(f"Terrain '{ob.name}' is not a mesh")
        for a in agents:
            if not _on_terrain(ob, depsgraph, a["position"]):
                raise BlenderSceneError(f"Agent '{a['id']}' is off the terrain '{ob.name}'")
        for key, name in names.items():
            if ".waypoints[" in key:
                i, k = (int(s.split("]")[0]) for s in key.split("[")[1:])
                if not _on_terrain(ob, depsgraph, agents[i]["waypoints"][k]["position"]):
                    raise BlenderSceneError(f"Waypoint '{name}' is off the terrain '{ob.name}'")
        terrain = {"mesh": _terrain_file(ob, depsgraph, folder).name}

    guidance = {
        "waypoints": settings.guide_waypoints, "obstacle_avoidance": settings.guide_obstacles,
        "agent_avoidance": settings.guide_agents, "social_groups": settings.guide_groups,
        "social_distance": settings.social_distance,
        "target_speed": settings.target_speed if settings.use_target_speed else None,
        "speed_limit": settings.speed_limit if settings.use_speed_limit else None,
        # as the panel shows them: weights for the 100-step sampler, which the engine scales for --steps
        # (trace/weights.py), the same as a scene file's or the defaults
        "weights": {"waypoint": settings.weight_waypoint, "agent_avoidance": settings.weight_agent,
                    "social_groups": settings.weight_group, "obstacle_avoidance": settings.weight_obstacle},
    }
    data = {"version": 1, "duration": settings.duration, "fps": max(1, min(240, round(scene.render.fps / scene.render.fps_base))),
            "seed": settings.seed, "agents": agents, "groups": list(groups.values()), "obstacles": obstacles,
            "walkable": walkable, "terrain": terrain, "guidance": guidance}
    return data, names


def name_the_object(message: str, names: dict) -> str:
    """Prefix an engine message such as `obstacles[1].polygon: ...` with the Blender object it is about, and
    name the obstacle one is inside of ("inside an obstacle (obstacles[2])" -> "inside obstacle 'Kiosk'")."""
    message = re.sub(r"an obstacle \((obstacles\[\d+\])(?:, ([^)]*))?\)",
                     lambda m: (f"obstacle '{names[m[1]]}'" + (f" ({m[2]})" if m[2] else "")) if m[1] in names else m[0],
                     message)
    m = re.match(r"agents\[(\d+)\] \(id .*?\)\.waypoints\[(\d+)\]", message)
    if m and f"agents[{m[1]}].waypoints[{m[2]}]" in names:
        return f"Waypoint '{names[f'agents[{m[1]}].waypoints[{m[2]}]']}': {message}"
    m = re.match(r"agents\[(\d+)\]", message)
    if m and m[0] in names:
        return f"Agent '{names[m[0]]}': {message}"
    m = re.match(r"(obstacles|walkable)\[(\d+)\]", message)
    if m and m[0] in names:
        kind = "Obstacle" if m[1] == "obstacles" else "Walkable area"
        return f"{kind} '{names[m[0]]}': {message}"
    return message
