"""The open-loop follower: what is executed is the plan itself (today's "plan, then animate")."""
from __future__ import annotations

from typing import Optional

import numpy as np

from .crowd_state import CrowdState, Plan, Segment
from .progress import Progress


class PlanFollower:
    """Executes the first `seconds` of every plan exactly; speeds are the plan's, or its steps' lengths."""
    progress_share = 0.0  # instant: the loop gives all of each step's progress to the planner

    def follow(self, plan: Plan, state: CrowdState, seconds: float, progress: Optional[Progress] = None) -> Segment:
        k = int(round(seconds / plan.dt))
        if not 0 < k <= plan.steps:
            raise ValueError(f"plan follower: {seconds} s is not within the plan's {plan.steps * plan.dt:.1f} s")
        positions = plan.positions[:, :k]
        if plan.speeds is not None:
            speeds = plan.speeds[:, :k]
        else:
            path = np.concatenate([state.positions[:, -1:], positions], 1)
            speeds = np.linalg.norm(np.diff(path, axis=1), axis=-1) / plan.dt
        return Segment(positions=positions, headings=plan.headings[:, :k], speeds=speeds)
