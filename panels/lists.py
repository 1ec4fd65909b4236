"""UI lists over the scene's objects, filtered to agents / to the active agent's waypoints."""
import bpy

from ..operators import physics_outcome


def _filter(ui_list, items, keep) -> tuple:
    flags = [ui_list.bitflag_filter_item if keep(ob) else 0 for ob in items]
    return flags, []


class CROWD_UL_agents(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        tp = item.trace_pace
        row = layout.row(align=True)
        row.label(text=item.name, icon='OUTLINER_OB_EMPTY')
        row.label(text=f"{tp.speed:.2f} m/s")
        row.label(text=f"{tp.height:.2f} m {tp.gender}")
        row.label(text=tp.group or "-")
        outcome = physics_outcome.list_label(tp.physics)  # after a physics Animate: fell / contacts
        if outcome is not None:
            row.label(text=outcome[0], icon=outcome[1])

    def filter_items(self, context, data, propname):
        return _filter(self, getattr(data, propname), lambda ob: ob.trace_pace.role == 'AGENT')


class CROWD_UL_waypoints(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        tp = item.trace_pace
        row = layout.row(align=True)
        row.label(text=f"{tp.order + 1}. {item.name}", icon='EMPTY_SINGLE_ARROW')
        row.label(text=f"at {tp.time:.1f} s" if tp.use_time else "any time")

    def filter_items(self, context, data, propname):
        from ..operators.authoring import active_agent
        agent = active_agent(context)
        items = getattr(data, propname)
        flags, _ = _filter(self, items, lambda ob: ob.trace_pace.role == 'WAYPOINT' and agent is not None
                           and ob.trace_pace.agent == agent)
        order = sorted(range(len(items)), key=lambda i: (not flags[i], items[i].trace_pace.order if flags[i] else 0, i))
        new_order = [0] * len(items)
        for pos, i in enumerate(order):
            new_order[i] = pos
        return flags, new_order


CLASSES = (CROWD_UL_agents, CROWD_UL_waypoints)
