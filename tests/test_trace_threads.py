"""Reproducibility across thread counts (issue 14): the same scene and seed give the same TRACE plan with 1
and 2 threads, bit for bit. With torch's own intra-op threading the plans of this scene differed by up to
1 mm (GroupNorm's backward, at least, splits its sums by thread count); over longer scenes the
sample choice and replanning amplified such differences to metres."""
import os

import numpy as np
import pytest
import torch

from trace_pace_addon.pipeline import plan
from trace_pace_addon.scene import CrowdScene
from trace_pace_addon.trace.planner import DEFAULT_WEIGHTS_FILE

pytestmark = pytest.mark.skipif(not DEFAULT_WEIGHTS_FILE.is_file(), reason="bundled TRACE weights missing")


def crossing(agents: int = 8, duration: float = 4.4) -> CrowdScene:
    """Two streams crossing a box obstacle (the bench scene's layout, fewer agents): all guidances act."""
    rows = []
    for i in range(agents):
        side, y = i % 2, -3.0 + 6.0 * (i // 2) / max(1, agents // 2 - 1)
        x0, x1 = (-6.0, 6.0) if side == 0 else (6.0, -6.0)
        rows.append({"id": f"p{i}", "position": [x0, y], "heading": 0.0 if side == 0 else np.pi, "speed": 1.3,
                     "waypoints": [{"position": [x1, -y]}]})
    return CrowdScene.from_dict({"version": 1, "duration": duration, "seed": 3, "agents": rows,
                                 "obstacles": [{"polygon": [[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]}]})


def test_a_scene_plans_identically_on_one_and_two_threads(monkeypatch):
    from trace_pace_addon.trace import sampler
    monkeypatch.setattr(sampler, "BLOCK_ROWS", 40)  # 8 agents x 20 samples in 4 blocks, not 1
    scene, threads = crossing(), torch.get_num_threads()
    results = []
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            results.append(plan(scene, "trace", planner_options={"samples": 20, "steps": 5}))
    finally:
        torch.set_num_threads(threads)
    one, two = results
    assert one.plan_positions.shape[1] == 45  # two plans: t = 0 and t = 2 s
    np.testing.assert_array_equal(one.plan_positions, two.plan_positions)


def test_network_threads_follow_torch_capped_by_the_usable_cores():
    from trace_pace_addon.trace.sampler import MAX_BLOCKS, default_workers
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert default_workers() == 1
        torch.set_num_threads(64)
        assert default_workers() == min(MAX_BLOCKS, len(os.sched_getaffinity(0)))
    finally:
        torch.set_num_threads(threads)


def test_batches_split_into_blocks_by_their_size_alone():
    from trace_pace_addon.trace.sampler import MAX_BLOCKS, blocks
    assert [blocks(r) for r in (1, 100, 160, 400, 600, 880, 10**6)] == [1, 1, 1, 2, 4, 4, MAX_BLOCKS]
