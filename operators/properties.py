"""Saved settings (Scene), per-object crowd roles (Object) and transient job state (WindowManager)."""
import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty,
                       PointerProperty, StringProperty)

PLANNERS = (("orca", "ORCA", "Rule-based collision avoidance (RVO2); fast, no weights needed"),
            ("trace", "TRACE", "Learned guided trajectory diffusion (needs the bundled weights)"))
MOTIONS = (("kinematic", "Kinematic", "Mocap-driven full-body locomotion following each plan"),
           ("physics", "Physics", "Simulated humanoids (MuJoCo, PACER) follow each plan: they can stumble, fall "
                                  "and touch obstacles and each other; needs the tracker policy"))
BAKE_STATES = (("NONE", "None", "Nothing baked"),
               ("CURRENT", "Current", "The baked crowd follows the current plan"),
               ("STALE", "Out of Date", "Plan ran after Animate: the baked rigs follow an older plan"))
GENDERS = (("neutral", "Neutral", ""), ("female", "Female", ""), ("male", "Male", ""))
ROLES = (("NONE", "None", ""), ("AGENT", "Agent", "A pedestrian's start (position and heading)"),
         ("WAYPOINT", "Waypoint", "A goal of one agent, in order"),
         ("PLAN", "Plan", "A planned path drawn by Plan"), ("BAKED", "Baked", "Part of the baked crowd"))


def _selects(role: str, index_prop: str):
    """An update callback: picking a row of a list of scene objects selects that object in the viewport."""
    def update(settings, context):
        objects = context.scene.objects
        index = getattr(settings, index_prop)
        if not 0 <= index < len(objects):
            return
        ob = objects[index]
        if ob.trace_pace.role != role or context.view_layer.objects.active == ob:
            return
        for other in context.selected_objects:
            other.select_set(False)
        if ob.name in context.view_layer.objects:
            ob.select_set(True)
            context.view_layer.objects.active = ob
    return update


class CROWD_PG_physics(bpy.types.PropertyGroup):
    """One agent's outcome of the last physics Animate (copied from the result's extras; shown, never edited)."""
    valid: BoolProperty(name="Has Physics", description="The last Animate simulated this agent")
    fell: BoolProperty(name="Fell")
    fell_time: FloatProperty(name="Fell At", unit='TIME')
    fell_position: FloatVectorProperty(name="Fell Near", size=3, unit='LENGTH')
    lost: BoolProperty(name="Lost Its Path", description="Got more than 0.5 m off its reference motion")
    lost_time: FloatProperty(name="Lost At", unit='TIME')
    obstacle_contacts: IntProperty(name="Obstacle Contacts")
    agent_contacts: IntProperty(name="Agent Contacts")
    first_contact_time: FloatProperty(name="First Contact", unit='TIME', default=-1.0)
    assist_mean: FloatProperty(name="Mean Assist", description="Mean root assist force, newtons")
    assist_max: FloatProperty(name="Max Assist", description="Largest root assist force, newtons")
    reference_error: FloatProperty(name="Off Reference", unit='LENGTH',
                                   description="Mean pelvis distance from the kinematic reference")


class CROWD_PG_object(bpy.types.PropertyGroup):
    role: EnumProperty(name="Role", items=ROLES, default='NONE')
    # Agent
    speed: FloatProperty(name="Speed", description="Preferred walking speed", default=1.2, min=0.0, max=5.0,
                         unit='VELOCITY')
    height: FloatProperty(name="Height", description="Body height, sole to top of head", default=1.75,
                          min=0.5, max=2.5, unit='LENGTH')
    gender: EnumProperty(name="Body", items=GENDERS, default='neutral')
    radius: FloatProperty(name="Radius", description="Collision disk radius", default=0.3, min=0.05, max=1.5,
                          unit='LENGTH')
    group: StringProperty(name="Group", description="Social group name; agents sharing it walk together")
    # Waypoint
    agent: PointerProperty(name="Agent", type=bpy.types.Object, description="The agent this waypoint belongs to")
    order: IntProperty(name="Order", min=0)
    use_time: BoolProperty(name="Timed", description="Arrive at this waypoint at a given time")
    time: FloatProperty(name="Arrival", description="Seconds from the start", default=5.0, min=0.0, unit='TIME')
    # Baked / plan objects remember which agent they show
    source: StringProperty(name="Source agent")
    # Agent and baked objects: the last physics Animate's outcome
    physics: PointerProperty(type=CROWD_PG_physics)


class CROWD_PG_settings(bpy.types.PropertyGroup):
    obstacles: PointerProperty(name="Obstacles", type=bpy.types.Collection,
                               description="Mesh objects agents walk around (footprint and height)")
    walkable: PointerProperty(name="Walkable Area", type=bpy.types.Object,
                              description="Mesh whose faces (seen from above) are where agents may walk")
    terrain: PointerProperty(name="Terrain", type=bpy.types.Object,
                             description="Ground mesh whose heights feed the maps and the motion")
    planner: EnumProperty(name="Planner", items=PLANNERS, default='orca')
    motion: EnumProperty(name="Motion", items=MOTIONS, default='kinematic')
    physics_clearance: FloatProperty(name="Physics Clearance", description="Physics motion: plan as if every "
                                     "agent were at least this wide a disc, since simulated bodies swing their "
                                     "arms and legs (0 = the agents' own radii)", default=0.55, min=0.0, max=1.0,
                                     unit='LENGTH')
    physics_value_guidance: BoolProperty(name="Physics Value Guidance", description="Physics motion with "
                                         "TRACE over terrain: also guide the plans by the physics tracker's value "
                                         "of them (how well it expects to follow each over the ground; flat "
                                         "scenes plan without it); off = the scene's guidance only",
                                         default=True)
    physics_speed_cap: BoolProperty(name="Physics Speed Cap", description="Physics motion: slow every plan along "
                                    "its path to the physics tracker's training top speed (2 m/s for the bundled "
                                    "one); off = follow plans at their own speed", default=True)
    duration: FloatProperty(name="Duration", default=10.0, min=0.1, max=600.0, unit='TIME')
    seed: IntProperty(name="Seed", default=0, min=0)
    samples: IntProperty(name="Samples", description="TRACE samples per agent", default=20, min=1, max=200)
    steps: IntProperty(name="Denoising Steps", description="100 = as trained; fewer (strided) is faster",
                       default=10, min=1, max=100)
    solver: EnumProperty(name="Solver", description="The denoising update between steps", items=(
        ('auto', "Auto", "DDPM at 100 steps; below, DDIM with eta 0.5 and half the guidance step (measured best)"),
        ('ddpm', "DDPM", "The reference's ancestral sampler"),
        ('ddim', "DDIM", "DDIM with stochasticity eta (1 = DDPM, 0 = deterministic)"),
        ('dpm2m', "DPM-Solver++(2M)", "Second order; eta > 0 adds its SDE noise")), default='auto')
    eta: FloatProperty(name="Eta", description="The solver's stochasticity (0 = deterministic)",
                       default=0.5, min=0.0, max=1.0)
    guidance_scale: FloatProperty(name="Guidance Scale", description="Clean guidance: the gradient step per "
                                  "denoising step (1 = the reference's)", default=0.5, min=0.0, soft_max=2.0)
    warm_steps: IntProperty(name="Warm-Start Steps", description="Replans start from the previous plan and run "
                            "only this many of the denoising steps (faster); 0 = every plan from noise",
                            default=0, min=0, max=100)
    guidance_mode: EnumProperty(name="Guidance", items=(
        ('clean', "Clean", "Guide the denoised prediction (the paper's default)"),
        ('noisy', "Noisy", "Guide the noisy posterior mean (ablation)"),
        ('filter', "Filter", "No gradient guidance; pick the best sample"),
        ('none', "None", "Plain sampling")), default='clean')
    selection: EnumProperty(name="Sample Choice", items=(
        ('joint', "Joint", "Each agent's own sample, chosen together so they still avoid each other"),
        ('scene', "One per Scene", "One sample index for every agent (the paper's filter)")), default='joint')
    cfg_weight: FloatProperty(name="Classifier-free Weight", description="w in (1+w) cond - w uncond",
                              default=0.0, min=-2.0, max=2.0)
    guide_waypoints: BoolProperty(name="Waypoints", default=True)
    guide_obstacles: BoolProperty(name="Obstacles", default=True)
    guide_agents: BoolProperty(name="Agents", default=True)
    guide_groups: BoolProperty(name="Groups", default=True)
    weight_waypoint: FloatProperty(name="Waypoint Weight", default=30000.0, min=0.0)
    weight_agent: FloatProperty(name="Agent Weight", default=1000.0, min=0.0)
    weight_group: FloatProperty(name="Group Weight", default=500.0, min=0.0)
    weight_obstacle: FloatProperty(name="Obstacle Weight", default=10.0, min=0.0,
                                   description="As for 100 denoising steps (like every weight here and in a scene "
                                               "file); the engine scales it by 100 / steps for fewer")
    social_distance: FloatProperty(name="Social Distance", default=0.2, min=0.0, max=5.0, unit='LENGTH')
    use_target_speed: BoolProperty(name="Target Speed")
    target_speed: FloatProperty(name="Target Speed", default=1.2, min=0.0, max=5.0, unit='VELOCITY')
    use_speed_limit: BoolProperty(name="Speed Limit")
    speed_limit: FloatProperty(name="Speed Limit", default=2.0, min=0.0, max=5.0, unit='VELOCITY')
    scatter_count: IntProperty(name="Count", default=10, min=1, max=2000)
    agent_index: IntProperty(name="Active Agent", update=_selects('AGENT', "agent_index"))
    waypoint_index: IntProperty(name="Active Waypoint", update=_selects('WAYPOINT', "waypoint_index"))
    # Results live beside the .blend under these ids (result_store); nothing else points at files.
    result_uid: StringProperty(name="Baked Result", description="Id of the engine result baked into this scene")
    plan_uid: StringProperty(name="Current Plan", description="Id of the engine result the plan curves show")
    plan_signature: StringProperty(description="What the current plan was made from (scene and planner "
                                               "settings); Animate reuses the plan while it matches")
    plan_agents: StringProperty(description="Per agent, what its plan was made from (JSON of jobs.agent_digests): "
                                            "Re-plan Changed plans again the agents that differ")
    bake_state: EnumProperty(name="Baked Crowd", items=BAKE_STATES, default='NONE')
    bake_fingerprint: StringProperty(description="The baked rigs, actions and frame range as baked: while "
                                                 "they match, export takes the engine's fast path")
    physics_status: StringProperty(name="Physics Outcome",
                                   description="The last physics Animate's summary (empty for other results)")


class CROWD_PG_job(bpy.types.PropertyGroup):
    running: BoolProperty()
    progress: FloatProperty(min=0.0, max=1.0, subtype='FACTOR')
    message: StringProperty()


CLASSES = (CROWD_PG_physics, CROWD_PG_object, CROWD_PG_settings, CROWD_PG_job)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Object.trace_pace = PointerProperty(type=CROWD_PG_object)
    bpy.types.Scene.trace_pace = PointerProperty(type=CROWD_PG_settings)
    bpy.types.WindowManager.trace_pace_job = PointerProperty(type=CROWD_PG_job)


def unregister():
    del bpy.types.WindowManager.trace_pace_job
    del bpy.types.Scene.trace_pace
    del bpy.types.Object.trace_pace
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
