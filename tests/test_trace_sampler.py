"""Guided sampling on an untrained (random) TRACE network: shapes, seeding, progress/cancel, and that
gradient guidance and filtering actually steer the result."""
import dataclasses

import numpy as np
import pytest
import torch

from trace_pace_addon.progress import Cancelled, Progress
from trace_pace_addon.trace import guidance as G
from trace_pace_addon.trace.config import DiffusionConfig, ModelConfig
from trace_pace_addon.trace.diffusion import Normaliser, Schedule, Stepper, cosine_alphas_cumprod
from trace_pace_addon.trace.model import TraceModel
from trace_pace_addon.trace import sampler as sampler_module
from trace_pace_addon.trace.sampler import Context, FixedPaths, SamplerOptions, WarmStart, sample

ORCA_ADD = [-3.54, 0.004, -1.36, 0.002, 0.015, 0.0006]
ORCA_DIV = [2.30, 0.46, 0.43, 0.19, 0.26, 0.18]


def tiny_model():
    torch.manual_seed(0)
    cfg = ModelConfig(map_encoder="light", light_map_width=8, map_feature_dim=8, history_hidden=(32,),
                      history_dim=16, cond_hidden=(32,), cond_dim=32, unet_base=8, unet_mults=(1, 2, 2), groups=4)
    return TraceModel(cfg, Normaliser.from_lists(ORCA_ADD, ORCA_DIV))


class PassThrough(torch.nn.Module):
    """A denoiser that predicts its own (normalised) noisy actions as the clean ones: what a trained
    denoiser does at low noise. It makes the effect of guidance visible without a trained network."""

    def forward(self, inp, t, cond):
        return inp[..., 4:6]


def context(n=3):
    g = torch.Generator().manual_seed(1)
    ego = torch.zeros(n, 31, 8)
    ego[..., 0] = torch.linspace(-3, 0, 31)  # walking along +x at 1 m/s
    ego[..., 2], ego[..., 4], ego[..., 5:7], ego[..., 7] = 1, 1, 0.6, 1
    world = torch.stack([torch.arange(n) * 3.0, torch.zeros(n), torch.zeros(n)], 1)
    return Context(ego_past=ego, neigh_past=torch.zeros(n, 2, 31, 8), raster=torch.rand(n, 2, 224, 224, generator=g),
                   speed0=torch.ones(n), world_from_agent=world)


def test_shapes_and_seeding():
    model, ctx, sch = tiny_model(), context(), Schedule(sample_steps=5)
    opts = SamplerOptions(samples=4, steps=5, mode="none")
    a = sample(model, sch, ctx, [], opts, seed=3)
    b = sample(model, sch, ctx, [], opts, seed=3)
    c = sample(model, sch, ctx, [], opts, seed=4)
    assert a.positions.shape == (3, 4, 52, 2) and a.headings.shape == (3, 4, 52) and a.chosen.tolist() == [0, 0, 0]
    np.testing.assert_array_equal(a.positions, b.positions)
    assert not np.allclose(a.positions, c.positions)
    # world frame: agent i starts from x = 3 i; its first planned step is within a few cm of it
    assert np.abs(a.positions[:, :, 0, 0] - np.arange(3)[:, None] * 3.0).max() < 0.5


def test_classifier_free_weight_changes_samples_but_w0_matches_conditional():
    model, ctx, sch = tiny_model(), context(), Schedule(sample_steps=4)
    base = sample(model, sch, ctx, [], SamplerOptions(samples=2, steps=4, mode="none"), seed=0)
    w0 = sample(model, sch, ctx, [], SamplerOptions(samples=2, steps=4, mode="none", w=0.0), seed=0)
    wneg = sample(model, sch, ctx, [], SamplerOptions(samples=2, steps=4, mode="none", w=-0.5), seed=0)
    np.testing.assert_array_equal(base.positions, w0.positions)
    assert not np.allclose(base.positions, wneg.positions)


def test_clean_and_noisy_guidance_pull_plans_to_the_waypoint():
    model, ctx, sch = tiny_model(), context(), Schedule(sample_steps=10)
    model.denoiser = PassThrough()
    goal = torch.tensor([[2.0, 2.0], [5.0, -2.0], [6.0, 2.5]])
    obj = [G.Objective("waypoint", 3e4, lambda p: G.waypoint_any_time(p.positions, goal))]
    reference = {"solver": "ddpm", "guidance_scale": 1.0}
    released_noisy = {**reference, "mode": "noisy", "noisy_scale": "none", "noisy_factor": 1.0}
    settings = {"none": {"mode": "none"}, "filter": {"mode": "filter"}, "clean": {"mode": "clean", **reference},
                "clean x0": {"mode": "clean", "through_denoiser": False, **reference}, "noisy released": released_noisy,
                "clean fast": {"mode": "clean"}, "noisy": {"mode": "noisy"}}
    err = {}
    for name, kw in settings.items():
        r = sample(model, sch, ctx, obj, SamplerOptions(samples=6, steps=10, **kw), seed=0)
        best, _ = r.best()
        err[name] = np.linalg.norm(best - goal.numpy()[:, None], axis=-1).min(1).mean()
        assert set(r.losses) == {"waypoint"} and r.losses["waypoint"].shape == (3, 6)
    none = err["none"]
    assert err["filter"] < none
    assert max(err["clean"], err["clean x0"], err["noisy released"], err["clean fast"]) < 0.6 * none
    # the noisy step now moves the mean as far as a tenth of clean guidance would: still a pull, smaller
    assert err["noisy released"] < err["noisy"] < 0.9 * none


def test_auto_options_are_the_reference_at_k_steps_and_the_fast_sampler_below():
    opts = SamplerOptions()
    assert opts.resolved(100, 100).solver == "ddpm" and opts.resolved(100, 100).guidance_scale == 1.0
    fast = opts.resolved(10, 100)
    assert (fast.solver, fast.eta, fast.guidance_scale) == ("ddim", 0.5, 0.5)
    assert SamplerOptions(solver="ddim").resolved(10, 100).eta == 1.0  # a named solver keeps its own default
    assert SamplerOptions(guidance_scale=2.0).resolved(10, 100).guidance_scale == 2.0


def test_progress_is_reported_and_cancel_propagates():
    model, ctx, sch = tiny_model(), context(2), Schedule(sample_steps=5)
    seen = []
    sample(model, sch, ctx, [], SamplerOptions(samples=1, steps=5, mode="none"), progress=Progress(lambda f, m: seen.append(f)))
    assert len(seen) == 5 and seen == sorted(seen) and seen[-1] == 1.0
    calls = []
    cancel = Progress(lambda f, m: calls.append(f), should_cancel=lambda: len(calls) >= 2)
    with pytest.raises(Cancelled):
        sample(model, sch, ctx, [], SamplerOptions(samples=1, steps=5, mode="none"), progress=cancel)


def test_schedule_strides_and_posterior_end():
    full, fast = Schedule(), Schedule(sample_steps=10)
    assert len(full.timesteps) == 100 and len(fast.timesteps) == 10
    assert fast.timesteps[0] == 0 and fast.timesteps[-1] == 99
    x0, xt = torch.randn(4, 52, 2), torch.randn(4, 52, 2)
    mean, std = fast.posterior(x0, xt, 0)
    torch.testing.assert_close(mean, x0)
    assert float(std) == 0
    ac = full.full_alphas_cumprod
    assert (ac[1:] < ac[:-1]).all() and 0 < float(ac[-1]) < 1e-3 < float(ac[0]) < 1


def test_schedule_from_a_config_uses_its_numbers():
    sch = Schedule.from_config(DiffusionConfig(steps=40, cosine_s=0.02, max_beta=0.5), sample_steps=8)
    assert sch.train_steps == 40 and len(sch.timesteps) == 8 and sch.timesteps[-1] == 39
    np.testing.assert_allclose(sch.full_alphas_cumprod.numpy(), cosine_alphas_cumprod(40, 0.02, 0.5), rtol=1e-6)
    assert not np.allclose(cosine_alphas_cumprod(40, 0.02, 0.5), cosine_alphas_cumprod(40))  # the config matters


def test_finalise_edits_plans_before_the_choice_and_guidance_only_losses_are_not_scored():
    model, ctx, sch = tiny_model(), context(n=1), Schedule(sample_steps=4)
    goal = torch.tensor([[1.0, 7.0]])
    waypoint = G.Objective("waypoint", 1.0, lambda p: G.waypoint_at_time(p.positions, goal, torch.tensor([51])))

    def finalise(p):  # sample 2 is moved onto the goal: the choice must see that
        pos = p.positions.clone()
        pos[:, 2] = goal[:, None]
        return G.Plans(pos, p.headings, p.speeds, p.start, p.dt)

    opts = SamplerOptions(samples=4, steps=4, mode="filter")
    r = sample(model, sch, ctx, [waypoint], opts, seed=0, finalise=finalise)
    assert r.chosen.tolist() == [2] and np.allclose(r.positions[0, 2], [1.0, 7.0])
    # a guidance-only loss that would prefer sample 0 is reported but does not change the choice
    favour0 = G.Objective("shaping", 1e6, lambda p: torch.arange(4.0)[None].expand(1, 4).clone(), select=False)
    r = sample(model, sch, ctx, [waypoint, favour0], opts, seed=0, finalise=finalise)
    assert r.chosen.tolist() == [2] and set(r.losses) == {"waypoint", "shaping"}
    # scored before the edit (an at-time loss the edit would zero): sample 2's move does not count
    unedited = dataclasses.replace(waypoint, unedited=True)
    plain = sample(model, sch, ctx, [waypoint], opts, seed=0)
    r = sample(model, sch, ctx, [unedited], opts, seed=0, finalise=finalise)
    np.testing.assert_allclose(r.losses["waypoint"], plain.losses["waypoint"], rtol=1e-6)
    assert r.chosen.tolist() == plain.chosen.tolist() and np.allclose(r.positions[0, 2], [1.0, 7.0])


def test_ddim_with_eta_1_is_the_ddpm_posterior_and_every_solver_ends_on_x0():
    sch = Schedule(sample_steps=10)
    x0, xt = torch.randn(4, 52, 2), torch.randn(4, 52, 2)
    ddpm, ddim = Stepper(sch, "ddpm"), Stepper(sch, "ddim", eta=1.0)
    for i in (9, 5, 1):
        (m1, s1), (m2, s2) = ddpm.step(x0, xt, i), ddim.step(x0, xt, i)
        torch.testing.assert_close(m1, m2, rtol=1e-4, atol=1e-5)
        assert abs(s1 - s2) < 1e-5 and ddpm.x0_coefficient(i) == pytest.approx(ddim.x0_coefficient(i), rel=1e-4)
    deterministic = Stepper(sch, "ddim", eta=0.0)
    assert deterministic.step(x0, xt, 5)[1] == 0.0 and deterministic.step(x0, xt, 5)[1] < ddpm.step(x0, xt, 5)[1]
    for solver, eta in (("ddpm", 1.0), ("ddim", 0.0), ("dpm2m", 0.0), ("dpm2m", 1.0)):
        mean, std = Stepper(sch, solver, eta).step(x0, xt, 0)
        torch.testing.assert_close(mean, x0)
        assert std == 0.0


def test_dpm2m_is_second_order_it_uses_the_previous_x0():
    sch = Schedule(sample_steps=10)
    xt, a, b = torch.randn(2, 52, 2), torch.randn(2, 52, 2), torch.randn(2, 52, 2)
    first = Stepper(sch, "dpm2m", 0.0).step(a, xt, 5)[0]
    after_a, after_b = Stepper(sch, "dpm2m", 0.0), Stepper(sch, "dpm2m", 0.0)
    after_a.step(a, xt, 6)
    after_b.step(b, xt, 6)
    torch.testing.assert_close(after_a.step(a, xt, 5)[0], first)  # constant x0: the extrapolation adds nothing
    assert not torch.allclose(after_b.step(a, xt, 5)[0], first)
    # the ODE step equals deterministic DDIM at first order
    torch.testing.assert_close(first, Stepper(sch, "ddim", 0.0).step(a, xt, 5)[0], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("solver,eta", [("ddim", 0.0), ("dpm2m", 0.0), ("dpm2m", 1.0)])
def test_few_step_solvers_are_guided_to_the_waypoint(solver, eta):
    model, ctx, sch = tiny_model(), context(), Schedule(sample_steps=10)
    model.denoiser = PassThrough()
    goal = torch.tensor([[2.0, 2.0], [5.0, -2.0], [6.0, 2.5]])
    obj = [G.Objective("waypoint", 3e4, lambda p: G.waypoint_any_time(p.positions, goal))]
    err = {}
    for mode in ("none", "clean"):
        best, _ = sample(model, sch, ctx, obj, SamplerOptions(samples=6, steps=10, mode=mode, solver=solver, eta=eta), seed=0).best()
        err[mode] = np.linalg.norm(best - goal.numpy()[:, None], axis=-1).min(1).mean()
    assert err["clean"] < 0.6 * err["none"]


def test_options_are_checked():
    for bad in ({"solver": "euler"}, {"eta": 1.5}, {"noisy_scale": "sigma"}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            SamplerOptions(**bad).check()


@pytest.mark.parametrize("mode,through", [("clean", True), ("clean", False), ("noisy", True)])
def test_the_same_seed_gives_the_same_samples_on_any_thread_count(mode, through, monkeypatch):
    monkeypatch.setattr(sampler_module, "BLOCK_ROWS", 4)  # 3 agents x 5 samples in 4 blocks
    model, ctx, sch = tiny_model(), context(), Schedule(sample_steps=4)
    goal = torch.tensor([[2.0, 2.0], [5.0, -2.0], [6.0, 2.5]])
    obj = [G.Objective("waypoint", 3e4, lambda p: G.waypoint_any_time(p.positions, goal)),
           G.agent_avoidance(1e3, torch.full((3,), 0.4), 0.2)]
    opts = SamplerOptions(samples=5, steps=4, mode=mode, through_denoiser=through, w=-0.5)
    threads = torch.get_num_threads()
    try:
        runs = []
        for n in (1, 2, 3):
            torch.set_num_threads(n)
            runs.append(sample(model, sch, ctx, obj, opts, seed=7))
    finally:
        torch.set_num_threads(threads)
    assert torch.get_num_threads() == threads  # restored
    for r in runs[1:]:
        np.testing.assert_array_equal(r.positions, runs[0].positions)
        np.testing.assert_array_equal(r.chosen, runs[0].chosen)
    assert runs[0].positions.shape == (3, 5, 52, 2)


def test_fixed_agents_keep_their_path_are_not_denoised_and_the_guidance_sees_them():
    model, ctx, sch = tiny_model(), context(n=3), Schedule(sample_steps=10)
    model.denoiser = PassThrough()
    rows = []
    forward = model.forward
    model.forward = lambda x, *a: (rows.append(len(x)), forward(x, *a))[1]
    spot = torch.tensor([3.0, 2.0])  # agent 1 stands 2 m to the side of its start
    standing = np.broadcast_to(spot.numpy(), (1, 52, 2)).copy()
    fixed = FixedPaths(np.array([False, True, False]), standing, np.zeros((1, 52)), np.zeros((1, 52)))
    seen = []

    def towards_agent_1(p):  # agent 0's end pulled to wherever agent 1 is: it must be the fixed spot
        seen.append(p.positions[1].detach().clone())
        gap = (p.positions[0, :, -1] - p.positions[1, :, -1]).norm(dim=-1)  # (S,)
        return torch.stack([gap, torch.zeros_like(gap), torch.zeros_like(gap)])

    pull = [G.Objective("pull", 50.0, towards_agent_1)]
    opts = SamplerOptions(samples=5, steps=10, mode="clean", solver="ddpm", guidance_scale=1.0)
    r = sample(model, sch, ctx, pull, opts, seed=0, fixed=fixed)
    assert r.positions.shape == (3, 5, 52, 2)
    np.testing.assert_allclose(r.positions[1], np.broadcast_to(standing, (5, 52, 2)), atol=1e-6)
    assert seen and all(torch.allclose(p, spot) for p in seen)
    assert rows and set(rows) == {10}  # agents 0 and 2 x 5 samples: agent 1 is never denoised
    unguided = sample(model, sch, ctx, pull, dataclasses.replace(opts, mode="none"), seed=0, fixed=fixed)
    gap = lambda res: np.linalg.norm(res.positions[0, :, -1] - spot.numpy(), axis=-1).mean()
    assert gap(r) < 0.5 * gap(unguided)  # the gradient through the inserted rows reaches agent 0
    # everyone fixed: nothing is denoised, the paths come back as given
    rows.clear()
    everyone = FixedPaths(np.ones(3, bool), np.broadcast_to(standing, (3, 52, 2)).copy(), np.zeros((3, 52)),
                          np.zeros((3, 52)))
    r = sample(model, sch, ctx, pull, opts, seed=0, fixed=everyone)
    assert rows == [] and np.allclose(r.positions, spot.numpy()) and r.chosen.shape == (3,)


def test_a_warm_started_replan_with_fixed_agents_starts_the_others_from_their_own_samples():
    model, ctx, sch = tiny_model(), context(n=3), Schedule(sample_steps=6)
    model.denoiser = PassThrough()  # samples as varied as the noise, so "from its own samples" shows
    opts = SamplerOptions(samples=4, steps=6, mode="filter", warm_steps=2)
    first = sample(model, sch, ctx, [], opts, seed=0)
    previous = WarmStart(0.0, first.headings, first.speeds)
    standing = np.full((1, 52, 2), 3.0)
    fixed = FixedPaths(np.array([False, True, False]), standing, np.zeros((1, 52)), np.zeros((1, 52)))
    steps = []
    forward = model.forward
    model.forward = lambda x, *a: (steps.append(len(x)), forward(x, *a))[1]
    warm = sample(model, sch, ctx, [], opts, seed=1, previous=previous, now=0.0, fixed=fixed)
    assert steps == [8, 8] and warm.chosen.shape == (3,) and warm.positions.shape == (3, 4, 52, 2)
    np.testing.assert_allclose(warm.positions[1], np.broadcast_to(standing, (4, 52, 2)))
    # from their own previous samples: nearer to them than a replan from noise
    cold = sample(model, sch, ctx, [], dataclasses.replace(opts, warm_steps=None), seed=1, fixed=fixed)
    off = lambda r: np.abs(r.positions[[0, 2]] - first.positions[[0, 2]]).mean()
    assert off(warm) < 0.5 * off(cold)
