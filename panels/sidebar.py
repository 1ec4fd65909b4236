"""The "Crowd" tab of the 3D viewport sidebar."""
import bpy

from ..operators import physics_outcome
from ..operators.authoring import active_agent


class _CrowdPanel:
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "Crowd"


class CROWD_PT_main(_CrowdPanel, bpy.types.Panel):
    bl_label = "Trace & Pace Crowd"

    def draw(self, context):
        layout = self.layout
        state = context.window_manager.trace_pace_job
        settings = context.scene.trace_pace
        row = layout.row(align=True)
        row.prop(settings, "planner", text="")
        row.prop(settings, "motion", text="")
        row = layout.row(align=True)
        row.operator("crowd.plan", icon='CURVE_PATH')
        row.operator("crowd.animate", icon='ARMATURE_DATA')
        # iteration: the selected or the edited agents only, the others kept where they walk
        row = layout.row(align=True)
        row.operator("crowd.plan", text="Re-plan Selected", icon='RESTRICT_SELECT_OFF').selected_only = True
        row.operator("crowd.animate", text="Animate Selected", icon='RESTRICT_SELECT_OFF').selected_only = True
        row = layout.row(align=True)
        row.operator("crowd.plan", text="Re-plan Changed", icon='GREASEPENCIL').changed_only = True
        row.operator("crowd.animate", text="Animate Changed", icon='GREASEPENCIL').changed_only = True
        if state.running:
            if hasattr(layout, "progress"):
                layout.progress(factor=state.progress, text=state.message)
            else:
                layout.label(text=f"{state.progress:.0%} {state.message}")
            layout.label(text="Esc cancels", icon='INFO')
        elif settings.bake_state == 'STALE':
            box = layout.box()  # the artist's choice: follow the new plan, or drop the old rigs
            box.label(text="Baked crowd is out of date", icon='ERROR')
            box.label(text="Plan ran after Animate: export refuses it", icon='BLANK1')
            row = box.row(align=True)
            row.operator("crowd.animate", text="Animate Again", icon='FILE_REFRESH')
            row.operator("crowd.clear", text="Remove Bake", icon='TRASH').what = 'BAKED'
        if not state.running and settings.physics_status:
            box = layout.box()  # the engine's summary, one clause per line so the sidebar does not clip it
            for i, part in enumerate(settings.physics_status.split("; ")):
                box.label(text=part[:1].upper() + part[1:], icon='PHYSICS' if i == 0 else 'BLANK1')
        row = layout.row(align=True)
        row.operator("crowd.export_usd", icon='EXPORT')
        row.operator("crowd.apply_result", icon='IMPORT', text="Apply File")
        row.operator("crowd.clear", icon='TRASH', text="")


class CROWD_PT_agents(_CrowdPanel, bpy.types.Panel):
    bl_label = "Agents"
    bl_parent_id = "CROWD_PT_main"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.trace_pace
        row = layout.row(align=True)
        row.operator("crowd.add_agent", icon='ADD')
        row.operator("crowd.scatter_agents", icon='PARTICLES')
        row.prop(settings, "scatter_count", text="")
        layout.template_list("CROWD_UL_agents", "", context.scene, "objects", settings, "agent_index", rows=4)
        agent = active_agent(context)
        if agent is not None:
            col = layout.column(align=True)
            col.label(text=agent.name, icon='OUTLINER_OB_EMPTY')
            for prop in ("speed", "height", "gender", "radius", "group"):
                col.prop(agent.trace_pace, prop)
            outcome = physics_outcome.lines(agent.trace_pace.physics)
            if outcome:
                box = layout.box()
                box.label(text="Last physics run", icon='PHYSICS')
                for text, icon in outcome:
                    box.label(text=text, icon=icon)


class CROWD_PT_waypoints(_CrowdPanel, bpy.types.Panel):
    bl_label = "Waypoints"
    bl_parent_id = "CROWD_PT_main"

    def draw(self, context):
        layout = self.layout
        row = layout.row()
        row.template_list("CROWD_UL_waypoints", "", context.scene, "objects", context.scene.trace_pace,
                          "waypoint_index", rows=3)
        col = row.column(align=True)
        col.operator("crowd.add_waypoint", icon='ADD', text="")
        col.operator("crowd.remove_waypoint", icon='REMOVE', text="")
        col.operator("crowd.move_waypoint", icon='TRIA_UP', text="").direction = 'UP'
        col.operator("crowd.move_waypoint", icon='TRIA_DOWN', text="").direction = 'DOWN'
        ob = context.active_object
        if ob is not None and ob.trace_pace.role == 'WAYPOINT':
            row = layout.row(align=True)
            row.prop(ob.trace_pace, "use_time")
            sub = row.row()
            sub.active = ob.trace_pace.use_time
            sub.prop(ob.trace_pace, "time")


class CROWD_PT_groups(_CrowdPanel, bpy.types.Panel):
    bl_label = "Social Groups"
    bl_parent_id = "CROWD_PT_main"

    def draw(self, context):
        layout = self.layout
        row = layout.row(align=True)
        row.operator("crowd.make_group", icon='COMMUNITY')
        row.operator("crowd.dissolve_group", icon='X')
        row.operator("crowd.select_group", icon='RESTRICT_SELECT_OFF', text="Members")
        agent = active_agent(context)
        if agent is not None and agent.trace_pace.group:
            members = [ob.name for ob in context.scene.objects
                       if ob.trace_pace.role == 'AGENT' and ob.trace_pace.group == agent.trace_pace.group]
            layout.label(text=f"{agent.trace_pace.group}: {', '.join(members)}")


class CROWD_PT_scene(_CrowdPanel, bpy.types.Panel):
    bl_label = "Scene Context"
    bl_parent_id = "CROWD_PT_main"
    bl_options = {'DEFAULT_CLOSED'}

    def draw(self, context):
        settings = context.scene.trace_pace
        col = self.layout.column()
        col.prop(settings, "obstacles")
        col.prop(settings, "walkable")
        col.prop(settings, "terrain")


class CROWD_PT_settings(_CrowdPanel, bpy.types.Panel):
    bl_label = "Settings"
    bl_parent_id = "CROWD_PT_main"
    bl_options = {'DEFAULT_CLOSED'}

    def draw(self, context):
        s = context.scene.trace_pace
        col = self.layout.column()
        col.prop(s, "duration")
        col.prop(s, "seed")
        col.prop(s, "social_distance")
        sub = col.row()
        sub.active = s.motion == 'physics'
        sub.prop(s, "physics_clearance")
        sub = col.row()
        sub.active = s.motion == 'physics'
        sub.prop(s, "physics_speed_cap")
        sub = col.row()
        sub.active = s.motion == 'physics' and s.planner == 'trace'
        sub.prop(s, "physics_value_guidance")
        row = col.row(align=True)
        row.prop(s, "use_target_speed", text="")
        sub = row.row()
        sub.active = s.use_target_speed
        sub.prop(s, "target_speed")
        row = col.row(align=True)
        row.prop(s, "use_speed_limit", text="")
        sub = row.row()
        sub.active = s.use_speed_limit
        sub.prop(s, "speed_limit")
        box = col.box()
        box.label(text="Guidance (TRACE)")
        box.active = s.planner == 'trace'
        box.prop(s, "samples")
        box.prop(s, "steps")
        box.prop(s, "solver")
        sub = box.column()
        sub.active = s.solver != 'auto'  # auto picks eta and the guidance step itself
        sub.prop(s, "eta")
        sub.prop(s, "guidance_scale")
        box.prop(s, "warm_steps")
        box.prop(s, "guidance_mode")
        box.prop(s, "selection")
        box.prop(s, "cfg_weight")
        for toggle, weight in (("guide_waypoints", "weight_waypoint"), ("guide_agents", "weight_agent"),
                               ("guide_groups", "weight_group"), ("guide_obstacles", "weight_obstacle")):
            row = box.row(align=True)
            row.prop(s, toggle)
            sub = row.row()
            sub.active = getattr(s, toggle)
            sub.prop(s, weight, text="")


CLASSES = (CROWD_PT_main, CROWD_PT_agents, CROWD_PT_waypoints, CROWD_PT_groups, CROWD_PT_scene, CROWD_PT_settings)
