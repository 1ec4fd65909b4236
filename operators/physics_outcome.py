"""A physics Animate's outcome, from the result's `physics_*` extras to what the panel shows.

The engine decides what happened (falls, contacts, assist) and words the summary (extra `physics_summary`,
added by the worker); this module only copies those numbers onto the agent objects and the baked objects
of each agent (`trace_pace.physics`) and keeps the summary's first line as the scene's status.
"""
import numpy as np

ENGINE_EVENT_KINDS = ("fell", "lost", "hit_obstacle", "hit_agent")  # pace.follow.EVENT_KINDS, for results without names


def per_agent(result) -> dict:
    """agent id -> the values of its CROWD_PG_physics, or {} when the result has no physics outcome."""
    x = result.extras
    if "physics_fell" not in x:
        return {}
    names = [str(k) for k in x["physics_event_kinds"]] if "physics_event_kinds" in x else list(ENGINE_EVENT_KINDS)
    kinds = [names[int(k)] for k in x["physics_event_kind"]]
    n = result.num_agents
    lost = np.asarray(x["physics_lost"], bool) if "physics_lost" in x else np.zeros(n, bool)
    out = {}
    for i, agent_id in enumerate(result.agent_ids):
        mine = [j for j, a in enumerate(x["physics_event_agent"]) if int(a) == i]
        falls = [j for j in mine if kinds[j] == "fell"]
        losses = [j for j in mine if kinds[j] == "lost"]
        contacts = [j for j in mine if kinds[j] in ("hit_obstacle", "hit_agent")]
        values = {
            "valid": True,
            "fell": bool(x["physics_fell"][i]),
            "lost": bool(lost[i]) or bool(losses),
            "lost_time": float(x["physics_event_time"][losses[0]]) if losses else 0.0,
            "obstacle_contacts": sum(kinds[j] == "hit_obstacle" for j in mine),
            "agent_contacts": sum(kinds[j] == "hit_agent" for j in mine),
            "first_contact_time": float(min(x["physics_event_time"][j] for j in contacts)) if contacts else -1.0,
            "assist_mean": float(x["physics_assist_force_mean"][i]),
            "assist_max": float(x["physics_assist_force_max"][i]),
            "reference_error": float(x["physics_reference_error"][i]),
            "fell_time": 0.0,
            "fell_position": (0.0, 0.0, 0.0),
        }
        if falls:
            values["fell_time"] = float(x["physics_event_time"][falls[0]])
            values["fell_position"] = tuple(float(v) for v in x["physics_event_position"][falls[0]])
        out[agent_id] = values
    return out


def status_line(result) -> str:
    """The engine's one-line summary ("physics: 1 of 3 fell; ...; root assist mean 40 N ..."), or ""."""
    x = result.extras
    if "physics_fell" not in x:
        return ""
    if "physics_summary" in x and np.size(x["physics_summary"]):
        return str(np.ravel(x["physics_summary"])[0]).strip()
    fell = int(np.sum(x["physics_fell"]))
    return (f"physics: {fell} of {result.num_agents} fell; root assist mean "
            f"{float(np.mean(x['physics_assist_force_mean'])):.0f} N")


def clear(scene) -> None:
    """Forget any earlier outcome: on every agent, and the status line."""
    for ob in scene.objects:
        if ob.trace_pace.physics.valid:
            ob.trace_pace.physics.valid = False
    scene.trace_pace.physics_status = ""


def apply(scene, result) -> int:
    """Copy the result's outcome onto its agents and their baked objects; returns how many agents got one."""
    clear(scene)
    values = per_agent(result)
    if not values:
        return 0
    for ob in scene.objects:
        tp = ob.trace_pace
        agent_id = ob.name if tp.role == 'AGENT' else tp.source if tp.role == 'BAKED' else None
        if agent_id in values:
            for key, value in values[agent_id].items():
                setattr(tp.physics, key, value)
    scene.trace_pace.physics_status = status_line(result)
    return len(values)


def lines(physics) -> list:
    """(text, icon) lines describing one agent's CROWD_PG_physics for the panel."""
    if not physics.valid:
        return []
    out = []
    if physics.fell:
        x, y, _ = physics.fell_position
        out.append((f"Fell at {physics.fell_time:.2f} s near ({x:.1f}, {y:.1f})", 'ERROR'))
    else:
        out.append(("Stayed on its feet", 'CHECKMARK'))
    if physics.lost:
        out.append((f"Lost its path at {physics.lost_time:.2f} s (0.5 m off)", 'ERROR'))
    contact = f"Contacts: {physics.obstacle_contacts} obstacle, {physics.agent_contacts} agent"
    if physics.first_contact_time >= 0.0:
        contact += f" (first at {physics.first_contact_time:.2f} s)"
    out.append((contact, 'MOD_PHYSICS'))
    out.append((f"Root assist: mean {physics.assist_mean:.0f} N, max {physics.assist_max:.0f} N", 'FORCE_FORCE'))
    out.append((f"Off reference: {physics.reference_error:.2f} m mean", 'DRIVER_DISTANCE'))
    return out


def list_label(physics) -> tuple:
    """The agent list's short column: (text, icon), or None without an outcome."""
    if not physics.valid:
        return None
    if physics.fell:
        return f"fell {physics.fell_time:.1f} s", 'ERROR'
    if physics.lost:
        return f"lost {physics.lost_time:.1f} s", 'ERROR'
    contacts = physics.obstacle_contacts + physics.agent_contacts
    return (f"{contacts} contacts" if contacts else "ok"), 'CHECKMARK'
