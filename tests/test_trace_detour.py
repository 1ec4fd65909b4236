"""Where no sample of a walker passes one standing in its way, TRACE bends the walker's plan round it
(`planner._detour`) before making it wait, unless the bend would take it into an obstacle."""
import numpy as np

from trace_pace_addon.trace import planner as P

RADII = np.array([0.3, 0.3])


def walker_and_stander(offset: float):
    """Agent 0 walks east at 1 m/s from (-2, offset) for 40 steps; agent 1 stands at the origin. One sample each."""
    t = np.arange(1, 41) * 0.1
    walk = np.stack([-2.0 + t, np.full_like(t, offset)], -1)
    stand = np.zeros((40, 2))
    positions = np.stack([walk[None], stand[None]])  # (2 agents, 1 sample, 40 steps, 2)
    speeds = np.stack([np.ones((1, 40)), np.zeros((1, 40))])
    headings = np.zeros((2, 1, 40))
    return positions, speeds, headings, np.array([[-2.0, offset], [0.0, 0.0]])


def run(offset: float, clearance):
    positions, speeds, headings, start = walker_and_stander(offset)
    P.separate(positions, np.zeros((2, 1)), np.array([0, 0]), RADII, steps=40, start=start, speeds=speeds,
               headings=headings, clearance=clearance)
    return positions, speeds


def gap(positions):
    return np.linalg.norm(positions[0, 0] - positions[1, 0], axis=-1).min()


def test_a_walker_steps_round_one_standing_in_its_way():
    positions, speeds = run(0.3, lambda p: np.full(len(p), np.inf))
    assert gap(positions) >= 0.6 - 1e-9  # clear of the stander
    assert positions[0, 0, -1, 0] > 1.9  # still walked its 4 m: no wait, no halt
    assert np.abs(positions[0, 0, -1, 1] - 0.3) < 0.05  # back on its line after passing
    assert speeds[0, 0].max() < 1.5  # a step aside, not a jump
    assert (positions[1, 0] == 0).all()  # the stander is left where it stands


def test_no_detour_into_an_obstacle():
    wall = lambda p: 0.7 - p[:, 1]  # a wall along y = 0.7, beside the walker's line (the way round the stander)
    positions, speeds = run(0.3, wall)
    assert np.abs(positions[0, 0, :, 1] - 0.3).max() < 1e-9  # the walker's line is unchanged
    assert gap(positions) >= 0.6 - 1e-9  # it yields instead: waits or stands until the way is clear


def test_without_a_clearance_check_separate_does_not_detour():
    positions, speeds, headings, start = walker_and_stander(0.3)
    P.separate(positions, np.zeros((2, 1)), np.array([0, 0]), RADII, steps=40, start=start, speeds=speeds,
               headings=headings)
    assert np.abs(positions[0, 0, :, 1] - 0.3).max() < 1e-9


def test_the_planner_detours_kinematic_plans_only(monkeypatch):
    """With physics (halt_touching) bent plans cost contacts, so the planner gives separate no clearance."""
    from trace_pace_addon.crowd_state import CrowdState
    from test_value_guidance_default import small_scene
    given = []
    original = P.separate

    def recording(*args, **kw):
        given.append(kw.get("clearance"))
        return original(*args, **kw)
    monkeypatch.setattr(P, "separate", recording)
    for touching in (False, True):
        P.TracePlanner(options={"halt_touching": touching}).plan(CrowdState.start(small_scene()))
    assert callable(given[0]) and given[1] is None
