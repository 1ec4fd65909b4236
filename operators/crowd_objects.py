"""Collections and objects the add-on owns; re-running replaces them instead of piling up copies."""
import bpy
from bpy.app.handlers import persistent

OWNED = "trace_pace_owned"  # custom property on the armatures, meshes and actions a bake makes
CROWD_COLLECTION = "Crowd"
PLANS_COLLECTION = "Crowd Plans"
WAYPOINTS_COLLECTION = "Crowd Waypoints"


def ensure_collection(scene: bpy.types.Scene, name: str) -> bpy.types.Collection:
    coll = bpy.data.collections.get(name)
    if coll is None:
        coll = bpy.data.collections.new(name)
    if coll.name not in scene.collection.children:
        scene.collection.children.link(coll)
    return coll


def make_visible(view_layer: bpy.types.ViewLayer, coll: bpy.types.Collection) -> None:
    """Un-exclude and unhide a top-level collection (editing its armatures needs them in the view layer)."""
    layer = view_layer.layer_collection.children.get(coll.name)
    if layer is not None:
        layer.exclude = False
        layer.hide_viewport = False
    coll.hide_viewport = False


def remove_role(role: str, sources=None) -> int:
    """Delete every object with this role (of the agents `sources` only, when given) and the data and actions
    only it used."""
    obs = [ob for ob in bpy.data.objects if ob.trace_pace.role == role
           and (sources is None or ob.trace_pace.source in sources)]
    doomed = set()
    for ob in obs:
        if ob.data is not None and ob.data.users <= 1:
            doomed.add(ob.data)
        ad = ob.animation_data
        if ad is not None and ad.action is not None and ad.action.users <= 1:
            doomed.add(ad.action)
    bpy.data.batch_remove(list(obs) + list(doomed))
    return len(obs)


def tag_owned(*ids) -> None:
    for data in ids:
        data[OWNED] = True


def _rig_gone(ob) -> bool:
    """A baked body whose rig was deleted (its parent and armature modifier target are cleared with it)."""
    if ob.type != 'MESH' or ob.trace_pace.role != 'BAKED' or ob.parent is not None:
        return False
    mods = [m for m in ob.modifiers if m.type == 'ARMATURE']
    return bool(mods) and all(m.object is None for m in mods)


def remove_orphans() -> int:
    """Clean up after the artist deleted rigs or agents: a rig's body, and the armatures, meshes and actions
    the bake made that nothing uses any more; an agent's waypoints. Returns how many objects went."""
    obs = [ob for ob in bpy.data.objects if _rig_gone(ob)
           or (ob.trace_pace.role == 'WAYPOINT' and ob.trace_pace.agent is None)]
    if obs:
        bpy.data.batch_remove(obs)
    data = [d for coll in (bpy.data.armatures, bpy.data.meshes, bpy.data.actions) for d in coll
            if d.users == 0 and d.get(OWNED)]
    if data:
        bpy.data.batch_remove(data)
    return len(obs)


_counts = [-1]


@persistent
def _after_update(scene, depsgraph=None):
    """depsgraph_update_post: when objects went away, remove what they leave behind."""
    count = len(bpy.data.objects)
    if count < _counts[0]:
        remove_orphans()
        count = len(bpy.data.objects)
    _counts[0] = count


@persistent
def _after_load(*_):
    _counts[0] = -1


def register():
    bpy.app.handlers.depsgraph_update_post.append(_after_update)
    bpy.app.handlers.load_post.append(_after_load)


def unregister():
    for handlers, fn in ((bpy.app.handlers.depsgraph_update_post, _after_update),
                         (bpy.app.handlers.load_post, _after_load)):
        if fn in handlers:
            handlers.remove(fn)


def agents(scene: bpy.types.Scene) -> list:
    return [ob for ob in scene.objects if ob.trace_pace.role == 'AGENT']


def waypoints_of(agent: bpy.types.Object, scene: bpy.types.Scene) -> list:
    """The agent's waypoints in walking order."""
    wps = [ob for ob in scene.objects if ob.trace_pace.role == 'WAYPOINT' and ob.trace_pace.agent == agent]
    return sorted(wps, key=lambda ob: (ob.trace_pace.order, ob.name))


def renumber_waypoints(agent: bpy.types.Object, scene: bpy.types.Scene) -> None:
    for k, wp in enumerate(waypoints_of(agent, scene)):
        wp.trace_pace.order = k
