"""Authoring: agents, scattering, waypoints and social groups. Plain objects the artist can drag."""
import math

import bpy
import numpy as np
from bpy.props import EnumProperty, FloatProperty, IntProperty
from mathutils import Vector

from . import crowd_objects
from .scene_from_blender import world_mesh, convex_hull_2d

AGENTS_COLLECTION = "Crowd Agents"


def _new_agent(context, location, heading: float, name: str = "Agent") -> bpy.types.Object:
    ob = bpy.data.objects.new(name, None)
    ob.empty_display_type = 'ARROWS'  # the X arrow shows the heading
    ob.empty_display_size = 0.5
    ob.location = location
    ob.rotation_euler = (0.0, 0.0, heading)
    ob.trace_pace.role = 'AGENT'
    crowd_objects.ensure_collection(context.scene, AGENTS_COLLECTION).objects.link(ob)
    return ob


def _select_only(context, obs) -> None:
    for ob in context.selected_objects:
        ob.select_set(False)
    for ob in obs:
        ob.select_set(True)
    if obs:
        context.view_layer.objects.active = obs[-1]


def active_agent(context):
    """The active agent, or the agent of the active waypoint."""
    ob = context.active_object
    if ob is None:
        return None
    if ob.trace_pace.role == 'WAYPOINT':
        return ob.trace_pace.agent
    return ob if ob.trace_pace.role == 'AGENT' else None


class CROWD_OT_add_agent(bpy.types.Operator):
    """Add a pedestrian at the 3D cursor, heading along the cursor's X axis"""
    bl_idname = "crowd.add_agent"
    bl_label = "Add Agent"
    bl_options = {'REGISTER', 'UNDO'}

    def execute(self, context):
        cursor = context.scene.cursor
        x_axis = cursor.matrix.to_3x3() @ Vector((1.0, 0.0, 0.0))
        ob = _new_agent(context, cursor.location.copy(), math.atan2(x_axis.y, x_axis.x))
        _select_only(context, [ob])
        return {'FINISHED'}


class CROWD_OT_scatter_agents(bpy.types.Operator):
    """Scatter pedestrians over the selected surface (mesh faces), keeping clear of each other and obstacles"""
    bl_idname = "crowd.scatter_agents"
    bl_label = "Scatter Agents"
    bl_options = {'REGISTER', 'UNDO'}
    # All in the redo panel; count and seed start from the sidebar's Count and the scene's Seed.
    count: IntProperty(name="Count", default=10, min=1, max=2000)
    seed: IntProperty(name="Seed", default=0, min=0)
    radius: FloatProperty(name="Radius", description="Each new agent's collision radius (spacing is twice it "
                          "plus the social distance)", default=0.3, min=0.05, max=1.5, unit='LENGTH')
    heading_mode: EnumProperty(name="Heading", items=(
        ('RANDOM', "Random", "Every agent faces a random direction"),
        ('DIRECTION', "Direction", "Every agent faces the given direction")), default='RANDOM')
    direction: FloatProperty(name="Direction", description="Heading of every agent (0 = +X, counter-clockwise)",
                             default=0.0, subtype='ANGLE')

    def execute(self, context):
        settings = context.scene.trace_pace
        if not self.properties.is_property_set("count"):
            self.count = settings.scatter_count
        if not self.properties.is_property_set("seed"):
            self.seed = settings.seed
        settings.scatter_count = self.count
        surface = context.active_object
        if surface is None or surface.type != 'MESH':
            self.report({'ERROR'}, "Select a mesh to scatter agents over")
            return {'CANCELLED'}
        depsgraph = context.evaluated_depsgraph_get()
        verts, tris = world_mesh(surface, depsgraph)
        corners = verts[tris]
        area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
        if len(tris) == 0 or area.sum() <= 0:
            self.report({'ERROR'}, f"Surface '{surface.name}' has no faces")
            return {'CANCELLED'}
        hulls = []
        if settings.obstacles is not None:
            for ob in settings.obstacles.all_objects:
                if ob.type == 'MESH' and ob != surface:
                    hull = convex_hull_2d(world_mesh(ob, depsgraph)[0][:, :2])
                    if len(hull) >= 3:
                        hulls.append(hull)
        taken = [np.array(a.matrix_world.translation[:2]) for a in crowd_objects.agents(context.scene)]
        spacing = 2 * self.radius + settings.social_distance
        rng = np.random.default_rng(self.seed)
        placed = []
        for _ in range(self.count * 50):
            if len(placed) == self.count:
                break
            t = rng.choice(len(tris), p=area / area.sum())
            u, v = rng.random(2)
            if u + v > 1:
                u, v = 1 - u, 1 - v
            p = corners[t, 0] + u * (corners[t, 1] - corners[t, 0]) + v * (corners[t, 2] - corners[t, 0])
            if any(np.hypot(*(p[:2] - q)) < spacing for q in taken) or any(_inside(h, p[:2]) for h in hulls):
                continue
            taken.append(p[:2])
            heading = float(rng.uniform(-math.pi, math.pi))  # drawn either way: same seed, same places
            ob = _new_agent(context, Vector(p), heading if self.heading_mode == 'RANDOM' else self.direction)
            ob.trace_pace.radius = self.radius
            placed.append(ob)
        if not placed:
            self.report({'ERROR'}, f"No room for agents on '{surface.name}'")
            return {'CANCELLED'}
        if len(placed) < self.count:
            self.report({'WARNING'}, f"Only {len(placed)} of {self.count} agents fit on '{surface.name}'")
        _select_only(context, placed)
        return {'FINISHED'}


def _inside(hull: np.ndarray, p) -> bool:
    """Point in a counter-clockwise convex polygon."""
    e = np.roll(hull, -1, axis=0) - hull
    w = p - hull
    return bool(np.all(e[:, 0] * w[:, 1] - e[:, 1] * w[:, 0] > 0))


class CROWD_OT_add_waypoint(bpy.types.Operator):
    """Add a waypoint for the active agent at the 3D cursor (after its last waypoint)"""
    bl_idname = "crowd.add_waypoint"
    bl_label = "Add Waypoint"
    bl_options = {'REGISTER', 'UNDO'}

    def execute(self, context):
        agent = active_agent(context)
        if agent is None:
            self.report({'ERROR'}, "Make an agent active first")
            return {'CANCELLED'}
        existing = crowd_objects.waypoints_of(agent, context.scene)
        wp = bpy.data.objects.new(f"{agent.name} waypoint", None)
        wp.empty_display_type = 'SPHERE'
        wp.empty_display_size = 0.25
        wp.location = context.scene.cursor.location
        wp.trace_pace.role = 'WAYPOINT'
        wp.trace_pace.agent = agent
        wp.trace_pace.order = len(existing)
        crowd_objects.ensure_collection(context.scene, crowd_objects.WAYPOINTS_COLLECTION).objects.link(wp)
        _select_only(context, [wp])
        return {'FINISHED'}


def _active_waypoint(op, context):
    ob = context.active_object
    if ob is None or ob.trace_pace.role != 'WAYPOINT' or ob.trace_pace.agent is None:
        op.report({'ERROR'}, "Make a waypoint active first")
        return None
    return ob


class CROWD_OT_move_waypoint(bpy.types.Operator):
    """Move the active waypoint earlier or later in its agent's route"""
    bl_idname = "crowd.move_waypoint"
    bl_label = "Reorder Waypoint"
    bl_options = {'REGISTER', 'UNDO'}
    direction: EnumProperty(items=(('UP', "Earlier", ""), ('DOWN', "Later", "")))

    def execute(self, context):
        wp = _active_waypoint(self, context)
        if wp is None:
            return {'CANCELLED'}
        route = crowd_objects.waypoints_of(wp.trace_pace.agent, context.scene)
        i = route.index(wp)
        j = i - 1 if self.direction == 'UP' else i + 1
        if 0 <= j < len(route):
            route[i], route[j] = route[j], route[i]
        for k, ob in enumerate(route):
            ob.trace_pace.order = k
        return {'FINISHED'}


class CROWD_OT_remove_waypoint(bpy.types.Operator):
    """Remove the active waypoint"""
    bl_idname = "crowd.remove_waypoint"
    bl_label = "Remove Waypoint"
    bl_options = {'REGISTER', 'UNDO'}

    def execute(self, context):
        wp = _active_waypoint(self, context)
        if wp is None:
            return {'CANCELLED'}
        agent = wp.trace_pace.agent
        bpy.data.objects.remove(wp)
        crowd_objects.renumber_waypoints(agent, context.scene)
        _select_only(context, [agent])
        return {'FINISHED'}


class CROWD_OT_make_group(bpy.types.Operator):
    """Make a social group of the selected agents (they will walk together)"""
    bl_idname = "crowd.make_group"
    bl_label = "Make Group"
    bl_options = {'REGISTER', 'UNDO'}

    def execute(self, context):
        members = [ob for ob in context.selected_objects if ob.trace_pace.role == 'AGENT']
        if len(members) < 2:
            self.report({'ERROR'}, "Select two or more agents to make a group")
            return {'CANCELLED'}
        used = {ob.trace_pace.group for ob in crowd_objects.agents(context.scene)}
        n = 1
        while f"Group {n}" in used:
            n += 1
        for ob in members:
            ob.trace_pace.group = f"Group {n}"
        self.report({'INFO'}, f"Group {n}: {len(members)} agents")
        return {'FINISHED'}


def _group_of_active(op, context):
    agent = active_agent(context)
    if agent is None or not agent.trace_pace.group:
        op.report({'ERROR'}, "Make an agent that is in a group active first")
        return None, []
    name = agent.trace_pace.group
    return name, [ob for ob in crowd_objects.agents(context.scene) if ob.trace_pace.group == name]


class CROWD_OT_dissolve_group(bpy.types.Operator):
    """Dissolve the active agent's social group"""
    bl_idname = "crowd.dissolve_group"
    bl_label = "Dissolve Group"
    bl_options = {'REGISTER', 'UNDO'}

    def execute(self, context):
        name, members = _group_of_active(self, context)
        if name is None:
            return {'CANCELLED'}
        for ob in members:
            ob.trace_pace.group = ""
        return {'FINISHED'}


class CROWD_OT_select_group(bpy.types.Operator):
    """Select every member of the active agent's social group"""
    bl_idname = "crowd.select_group"
    bl_label = "Select Group Members"
    bl_options = {'REGISTER', 'UNDO'}

    def execute(self, context):
        name, members = _group_of_active(self, context)
        if name is None:
            return {'CANCELLED'}
        active = context.active_object
        _select_only(context, [m for m in members if m != active] + [active])
        return {'FINISHED'}


CLASSES = (CROWD_OT_add_agent, CROWD_OT_scatter_agents, CROWD_OT_add_waypoint, CROWD_OT_move_waypoint,
           CROWD_OT_remove_waypoint, CROWD_OT_make_group, CROWD_OT_dissolve_group, CROWD_OT_select_group)
