"""Progress says which plan and stage run, and how long is left (issue 13): prefixes, the loop's stage
names, the time-left estimate and the worker's progress lines."""
import io
import json
from contextlib import redirect_stdout

import numpy as np

from trace_pace_addon.crowd_state import Plan
from trace_pace_addon.loop import run
from trace_pace_addon.plan_follower import PlanFollower
from trace_pace_addon.progress import Clock, Progress, format_remaining
from trace_pace_addon.scene import CrowdScene
from trace_pace_addon.worker import progress_lines


class FakeTime:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_sub_progress_prefixes_its_messages_and_keeps_empty_ones_empty():
    seen = []
    root = Progress(lambda f, m: seen.append((round(f, 3), m)))
    child = root.sub(0.5, 1.0, "motion: ").sub(0.0, 0.5, "chunk 1: ")
    child.report(0.5, "foot locking")
    child.report(1.0)
    assert seen == [(0.625, "motion: chunk 1: foot locking"), (0.75, "")]


class Walker:
    """A planner that walks everyone east for 3 s and reports halfway."""
    name = "walker"

    def plan(self, state, progress=None):
        progress.report(0.5, "halfway")
        n = len(state.scene.agents)
        steps = np.arange(1, 31)[None, :, None] * [0.1, 0.0]
        return Plan(positions=state.positions[:, -1:] + steps, headings=np.zeros((n, 30)))


def test_loop_messages_name_the_plan_and_its_start():
    scene = CrowdScene.from_dict({"version": 1, "duration": 7.0, "seed": 0,
                                  "agents": [{"id": "a", "position": [0, 0]}]})
    seen = []
    run(scene, Walker(), PlanFollower(), replan_every=2.0, progress=Progress(lambda f, m: seen.append(m)))
    planned = [m for m in seen if m.endswith("halfway")]
    assert planned == ["WALKER plan 1, 0.0 s: halfway", "WALKER plan 2, 2.0 s: halfway", "WALKER plan 3, 4.0 s: halfway"]


def test_time_left_is_extrapolated_once_it_can_be_told():
    now = FakeTime()
    clock = Clock(now)
    now.t += 0.5
    assert clock.remaining(0.5) is None  # too soon
    now.t += 9.5
    assert clock.remaining(0.01) is None  # too little done
    assert clock.remaining(0.25) == 30.0
    assert clock.remaining(1.0) == 0.0
    assert format_remaining(30.0) == "about 30 s left" and format_remaining(0.2) == "about 1 s left"
    assert format_remaining(600) == "about 10 min left" and format_remaining(None) == ""


def test_worker_progress_lines_carry_the_estimate():
    now = FakeTime()
    report = progress_lines(Clock(now))
    out = io.StringIO()
    with redirect_stdout(out):
        report(0.0, "starting")
        now.t += 4.0
        report(0.2, "ORCA plan 1, 0.0 s: ORCA 2.0 / 10.0 s")
    first, second = (json.loads(line) for line in out.getvalue().splitlines())
    assert first == {"progress": 0.0, "message": "starting"}
    assert second == {"progress": 0.2, "message": "ORCA plan 1, 0.0 s: ORCA 2.0 / 10.0 s", "eta": 16.0}
