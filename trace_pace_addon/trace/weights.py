"""Guidance weights (no torch, so the Blender add-on can read them): the released ones and their scaling
for strided samplers.

A weight means one thing everywhere: its value for the 100-step sampler the released weights go with. The
defaults, a scene's `guidance.weights` (JSON, command line) and Blender's panel all give weights that way,
and the planner scales them, once, for the sampler's step count (`weights_for`)."""
from __future__ import annotations

from typing import Optional

DEFAULT_WEIGHTS = {  # released evaluation configs; target/min speed, speed limit and value are ours
    "waypoint": 30000.0, "global_waypoint": 10000.0, "agent_avoidance": 1000.0, "social_groups": 500.0,
    "obstacle_avoidance": 10.0, "target_speed": 1000.0, "speed_limit": 1000.0, "min_speed": 1000.0,
    "value": 1000.0,
}
REFERENCE_STEPS = 100  # the released weights go with the 100-step sampler


def weights_for_steps(steps: int, base: Optional[dict] = None) -> dict:
    """Weights given for the 100-step sampler (`base`, default the released ones) as a `steps`-step sampler
    should use them. Guidance takes one gradient step per denoising step; the waypoint and agent terms are
    strong enough at 10 steps, but the obstacle term loses most of its effect, so its weight grows by
    100 / steps (validation sweep in docs/results/trace_notes.md: at 10 steps, obstacle collisions
    0.025 -> 0.013)."""
    weights = dict(DEFAULT_WEIGHTS if base is None else base)
    if "obstacle_avoidance" in weights:
        weights["obstacle_avoidance"] *= REFERENCE_STEPS / max(1, min(steps, REFERENCE_STEPS))
    return weights


def weights_for(steps: int, given: Optional[dict] = None) -> dict:
    """What a `steps`-step sampler uses: the defaults with a scene's `given` weights over them, all scaled
    for the step count alike (a given weight equal to the default changes nothing)."""
    return weights_for_steps(steps, {**DEFAULT_WEIGHTS, **(given or {})})
