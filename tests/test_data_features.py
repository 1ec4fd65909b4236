"""One definition of the model's history inputs: a training sample and the planner's context built from
the same histories hold the same features."""
import numpy as np

from trace_pace_addon import maps
from trace_pace_addon.data.features import MODEL_NEIGHBOURS
from trace_pace_addon.data.samples import HISTORY, MAX_NEIGHBORS, scene_samples
from trace_pace_addon.trace.planner import Tracks, build_context


def test_training_samples_and_planner_context_agree():
    rng = np.random.default_rng(0)
    agents, frames = 24, HISTORY + 52
    pos = np.cumsum(rng.normal(0, 0.1, (agents, frames, 2)), 1) + rng.uniform(-10, 10, (agents, 1, 2))
    head = rng.uniform(-np.pi, np.pi, (agents, frames))
    extent = rng.uniform(0.4, 0.9, (agents, 2))
    # the only sample of each agent has its current frame at HISTORY - 1: the planner's 31-frame window
    samples = scene_samples(pos, head, np.ones((agents, frames), dtype=bool), extent, stride=100)
    assert samples["t0"].tolist() == [HISTORY - 1] * agents and samples["neigh_past"].shape[1] == MAX_NEIGHBORS
    window = slice(0, HISTORY)
    tracks = Tracks(pos[:, window], head[:, window], np.ones((agents, HISTORY), dtype=bool), np.ones(agents))
    raster = maps.WorldRaster.from_polygons([], None, (-30, -30, 30, 30))
    ctx = build_context(tracks, extent, raster, HISTORY, 0.1)
    np.testing.assert_allclose(ctx.ego_past.numpy(), samples["ego_past"], atol=1e-5)
    # the planner sees the MODEL_NEIGHBOURS nearest, the first of the cache's (nearest first)
    neigh = samples["neigh_past"]
    assert (np.abs(neigh[:, MODEL_NEIGHBOURS:]).sum(axis=(2, 3)) > 0).any()  # crowded: some were left out
    np.testing.assert_allclose(ctx.neigh_past.numpy(), neigh[:, :MODEL_NEIGHBOURS], atol=1e-5)
