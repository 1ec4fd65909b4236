"""Top-down picture of a planned scene: obstacles filled, walkable area outlined, plans as lines with start
markers and headings, waypoints as stars. Matplotlib's Agg backend, so it works headless."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .scene import CrowdScene


def plot_scene(scene: CrowdScene, result_or_positions, out_png: str | Path, title: str = "") -> Path:
    """Draw `scene` with plans from a CrowdResult or an (N, T, 2) array of positions; returns the PNG path."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    positions = getattr(result_or_positions, "plan_positions", result_or_positions)
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 3 or positions.shape[0] != len(scene.agents) or positions.shape[2] != 2:
        raise ValueError(f"positions: expected ({len(scene.agents)}, T, 2), got {positions.shape}")
    planner = getattr(result_or_positions, "planner", "")

    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    for w in scene.walkable:
        ring = np.vstack([w, w[:1]])
        ax.plot(ring[:, 0], ring[:, 1], color="tab:green", lw=1.5, ls="--")
    for o in scene.obstacles:
        ax.fill(*np.asarray(o.polygon).T, color="0.35", alpha=0.85, lw=0)
    colors = plt.get_cmap("tab20")(np.linspace(0, 1, max(len(scene.agents), 1), endpoint=False))
    for i, agent in enumerate(scene.agents):
        c = colors[i % len(colors)]
        p = positions[i]
        ax.plot(p[:, 0], p[:, 1], color=c, lw=1.6)
        ax.add_patch(plt.Circle(p[0], agent.body.radius, color=c, fill=False, lw=1.2))
        ax.plot(*p[0], "o", color=c, ms=4)
        ax.arrow(p[0, 0], p[0, 1], 0.6 * np.cos(agent.heading), 0.6 * np.sin(agent.heading),
                 color=c, width=0.03, head_width=0.2, length_includes_head=True)
        if agent.past:
            past = np.asarray(agent.past)
            ax.plot(past[:, 0], past[:, 1], color=c, lw=1.0, ls=":")
        if agent.waypoints:
            wp = np.array([w.position for w in agent.waypoints])
            ax.plot(wp[:, 0], wp[:, 1], "*", color=c, ms=13, mec="k", mew=0.6)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    ax.set_title(title or f"{len(scene.agents)} agents, {scene.duration:g} s" + (f", {planner}" if planner else ""))
    return _save(fig, out_png)


def _save(fig, out_png: str | Path) -> Path:
    """Write the figure to a temporary file beside `out_png`, renamed over it once complete: a kill or a full
    disk leaves an earlier picture as it was (result.atomic_output)."""
    import matplotlib.pyplot as plt

    from .result import atomic_output
    try:
        with atomic_output(out_png, "picture") as tmp:
            fig.savefig(tmp, bbox_inches="tight")
    finally:
        plt.close(fig)
    return Path(out_png)


def plot_motion_preview(scene: CrowdScene, result, out_png: str | Path, panels: int = 4) -> Path:
    """Full-body motion at `panels` instants, 3-D stick figures over the obstacles' footprints; fallen or lost
    physics agents drawn in red. Returns the PNG path."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .motion.skeleton import PARENTS

    joints = np.asarray(result.motion["joint_positions"], dtype=np.float64)
    frames = joints.shape[1]
    failed = np.zeros(len(scene.agents), bool)
    for key in ("physics_fell", "physics_lost"):
        if key in result.extras:
            failed |= np.asarray(result.extras[key], bool)
    lo, hi = joints[..., :2].reshape(-1, 2).min(0) - 1, joints[..., :2].reshape(-1, 2).max(0) + 1
    fig = plt.figure(figsize=(4.2 * panels, 4.6), dpi=100)
    for k, f in enumerate(np.linspace(0, frames - 1, panels).round().astype(int)):
        ax = fig.add_subplot(1, panels, k + 1, projection="3d")
        for o in scene.obstacles:
            ring = np.vstack([o.polygon, o.polygon[:1]])
            ax.plot(ring[:, 0], ring[:, 1], 0 * ring[:, 0], color="0.3")
            ax.plot(ring[:, 0], ring[:, 1], 0 * ring[:, 0] + o.height, color="0.6")
        for i in range(len(scene.agents)):
            j = joints[i, f]
            color = "tab:red" if failed[i] else "tab:blue"
            for c in range(1, 24):
                ax.plot(*np.stack([j[c], j[PARENTS[c]]]).T, color=color, lw=1.0)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(0, max(2.0, joints[..., 2].max()))
        ax.set_box_aspect((hi[0] - lo[0], hi[1] - lo[1], max(2.0, joints[..., 2].max())))
        ax.view_init(elev=25, azim=-60)
        ax.set_title(f"t = {f / float(result.motion['fps']):.1f} s")
        ax.set_axis_off()
    return _save(fig, out_png)
