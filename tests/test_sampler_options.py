"""The sampler options users set (solver, eta, guidance_scale) next to steps and samples: the CLI and worker
flags, their validation (errors that name the field), and that they reach the sampler's denoising updates."""
import json
import signal

import numpy as np
import pytest
import torch

from trace_pace_addon import cli, worker
from trace_pace_addon.pipeline import PipelineError, make_planner, plan
from trace_pace_addon.scene import CrowdScene
from trace_pace_addon.trace import sampler as S
from trace_pace_addon.trace.planner import DEFAULT_WEIGHTS_FILE, sampler_options

needs_weights = pytest.mark.skipif(not DEFAULT_WEIGHTS_FILE.is_file(), reason="bundled TRACE weights missing")


def parse(*flags):
    return cli.build_parser().parse_args(["plan", "scene.json", "--planner", "trace", "--out", "x.npz", *flags])


def test_cli_flags_become_planner_options():
    args = parse("--solver", "ddim", "--eta", "0.2", "--guidance-scale", "0.7", "--steps", "8", "--warm-steps", "4")
    assert cli.planner_options(args) == {"solver": "ddim", "eta": 0.2, "guidance_scale": 0.7, "steps": 8, "warm_steps": 4}
    assert cli.planner_options(parse()) == {}  # unset: the planner's defaults
    o = sampler_options(cli.planner_options(args))
    assert (o.solver, o.eta, o.guidance_scale, o.steps, o.warm_steps) == ("ddim", 0.2, 0.7, 8, 4)


@pytest.mark.parametrize("flags, message", [
    (("--eta", "1.5"), "argument --eta: must be in [0, 1], got 1.5"),
    (("--eta", "half"), "argument --eta: expected a number, got 'half'"),
    (("--guidance-scale", "-1"), "argument --guidance-scale: must be a finite number >= 0, got -1"),
    (("--guidance-scale", "inf"), "argument --guidance-scale: must be a finite number >= 0, got inf"),
    (("--solver", "euler"), "argument --solver: invalid choice: 'euler'"),
    (("--warm-steps", "two"), "argument --warm-steps: invalid int value: 'two'"),
])
def test_cli_refuses_bad_values_naming_the_flag(flags, message, capsys):
    with pytest.raises(SystemExit) as e:
        parse(*flags)
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_worker_takes_the_flags_and_reports_bad_ones_as_one_json_line(capsys):
    args = worker.build_parser().parse_args(["--scene", "s.json", "--planner", "trace", "--solver", "dpm2m",
                                             "--eta", "0", "--guidance-scale", "1"])
    assert cli.planner_options(args) == {"solver": "dpm2m", "eta": 0.0, "guidance_scale": 1.0}
    saved = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        code = worker.main(["--scene", "s.json", "--planner", "trace", "--eta", "2"])
    finally:
        signal.signal(signal.SIGINT, saved[0])
        signal.signal(signal.SIGTERM, saved[1])
    line = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert code == worker.EXIT_FAILED and "--eta: must be in [0, 1], got 2" in line["error"]


@pytest.mark.parametrize("options, message", [
    ({"solver": "euler"}, "solver: expected one of ddpm, ddim, dpm2m, auto, got 'euler'"),
    ({"eta": 1.5}, "eta: must be in [0, 1], got 1.5"),
    ({"eta": "half"}, "eta: expected a number, got 'half'"),
    ({"guidance_scale": -0.5}, "guidance_scale: must be a finite number >= 0, got -0.5"),
    ({"guidance_scale": float("nan")}, "guidance_scale: must be a finite number >= 0, got nan"),
])
def test_planner_options_refuse_bad_values_naming_the_field(options, message):
    with pytest.raises(PipelineError) as e:  # the user's mistake: one line on the command line, no traceback
        sampler_options(options)
    assert str(e.value) == message and isinstance(e.value, ValueError)


def test_the_command_line_reports_a_bad_option_in_one_line(tmp_path, capsys):
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps(small_scene().to_dict()))
    code = cli.main(["plan", str(scene), "--planner", "trace", "--samples", "0", "--out", str(tmp_path / "r.npz")])
    err = capsys.readouterr().err.strip()
    assert code != 0 and err == "error: samples: must be at least 1, got 0"


def test_auto_resolves_to_the_few_step_sampler_below_k_and_the_reference_at_k():
    few = sampler_options({}).resolved(10, 100)
    assert (few.solver, few.eta, few.guidance_scale) == tuple(S.FEW_STEPS[k] for k in ("solver", "eta", "guidance_scale"))
    full = sampler_options({"steps": 100}).resolved(100, 100)
    assert (full.solver, full.eta, full.guidance_scale) == ("ddpm", 1.0, 1.0)
    given = sampler_options({"solver": "ddim", "eta": 0.0, "guidance_scale": 2.0}).resolved(10, 100)
    assert (given.solver, given.eta, given.guidance_scale) == ("ddim", 0.0, 2.0)


def small_scene():
    return CrowdScene.from_dict({"version": 1, "duration": 2.0, "seed": 1, "agents": [
        {"id": "a", "position": [0.0, 0.0], "heading": 0.0, "speed": 1.2, "waypoints": [{"position": [6.0, 0.0]}]},
        {"id": "b", "position": [6.0, 0.5], "heading": 3.14, "speed": 1.2, "waypoints": [{"position": [0.0, 0.5]}]}]})


@needs_weights
def test_the_options_reach_the_sampler_steps(monkeypatch):
    seen = []
    real_step, real_grad = S.Stepper.step, S._loss_gradient

    def step(self, x0, x_t, i):
        seen.append((self.solver, self.eta))
        return real_step(self, x0, x_t, i)

    grads = []

    def loss_gradient(*a):
        g = real_grad(*a)
        grads.append(g)
        return g

    monkeypatch.setattr(S.Stepper, "step", step)
    monkeypatch.setattr(S, "_loss_gradient", loss_gradient)
    results = {}
    for scale in (0.0, 1.0):
        seen.clear()
        options = {"samples": 3, "steps": 4, "solver": "dpm2m", "eta": 0.3, "guidance_scale": scale,
                   "through_denoiser": False}
        results[scale] = plan(small_scene(), "trace", planner_options=options).plan_positions
        assert seen == [("dpm2m", 0.3)] * 4
    assert any(g is not None for g in grads)  # guidance was active: its scale is what differs
    no_guidance = plan(small_scene(), "trace", planner_options={
        "samples": 3, "steps": 4, "solver": "dpm2m", "eta": 0.3, "guidance_mode": "filter"}).plan_positions
    np.testing.assert_array_equal(results[0.0], no_guidance)  # scale 0 = no gradient step
    assert not np.allclose(results[1.0], no_guidance)
    assert make_planner("trace", {"solver": "ddim"}).options.solver == "ddim"


def test_warm_start_actions_continue_the_previous_plan_from_where_it_has_got_to():
    from trace_pace_addon.trace.diffusion import unicycle_rollout
    g = torch.Generator().manual_seed(0)  # 2 agents x 3 samples
    actions = torch.stack([torch.randn(2, 3, 52, generator=g) * 0.3, torch.randn(2, 3, 52, generator=g) * 0.1], -1)
    states = unicycle_rollout(actions, torch.tensor([[1.0, 1.3, 0.8], [0.5, 1.0, 1.2]]), 0.1)
    previous = S.WarmStart(time=4.0, headings=states[..., 3].numpy() + 3.0, speeds=states[..., 2].numpy())
    out = previous.actions(now=6.0, dt=0.1, horizon=52)  # 20 steps on: actions 20..51, then straight on
    assert out.shape == (2, 3, 52, 2)
    torch.testing.assert_close(out[..., :32, :], actions[..., 20:, :], atol=1e-4, rtol=1e-4)
    assert (out[..., 32:, :] == 0).all()


def test_warm_start_option_is_checked_off_by_default_and_auto_is_half_the_steps_below_k():
    for bad in (-2, 1.5, "3", "half", True):
        with pytest.raises(PipelineError, match=r"warm_steps: must be 'auto' or a whole number >= 0 \(0: off\)"):
            sampler_options({"warm_steps": bad})
    assert sampler_options({"warm_steps": 4}).warm_steps == 4
    assert sampler_options({}).resolved(10, 100).warm_steps is None  # the planner's default: off
    auto = [sampler_options({"steps": k, "warm_steps": "auto"}).resolved(k, 100).warm_steps for k in (1, 5, 10, 20, 100)]
    assert auto == [1, 2, 5, 10, None]
    assert sampler_options({"warm_steps": 0}).resolved(10, 100).warm_steps is None  # 0: off
    assert S.SamplerOptions().resolved(10, 100).warm_steps is None  # the sampler's own default: off


def six_seconds():
    scene = small_scene()
    scene.duration = 6.0  # two plans: t = 0 and t = 2 s (it reaches the end)
    return scene


@needs_weights
def test_replans_start_from_the_previous_plan_in_warm_steps(monkeypatch):
    calls = []
    real_step = S.Stepper.step

    def step(self, x0, x_t, i):
        calls.append(i)
        return real_step(self, x0, x_t, i)

    monkeypatch.setattr(S.Stepper, "step", step)
    options = {"samples": 3, "steps": 6}
    cold = plan(six_seconds(), "trace", planner_options=options).plan_positions  # the default: from noise
    assert calls == [5, 4, 3, 2, 1, 0] * 2
    calls.clear()
    warm = plan(six_seconds(), "trace", planner_options={**options, "warm_steps": 2}).plan_positions
    assert calls == [5, 4, 3, 2, 1, 0, 1, 0]  # the first plan from noise, the replan the last 2 steps
    np.testing.assert_array_equal(warm[:, :21], cold[:, :21])  # the first plan's executed 2 s are the same
    assert not np.allclose(warm, cold)
    calls.clear()
    plan(six_seconds(), "trace", planner_options={**options, "warm_steps": "auto"})
    assert calls == [5, 4, 3, 2, 1, 0, 2, 1, 0]  # auto: half the steps
    calls.clear()
    same = plan(six_seconds(), "trace", planner_options={**options, "warm_steps": 6}).plan_positions
    np.testing.assert_array_equal(same, cold)  # as many steps as the chain: no warm start


@needs_weights
def test_warm_started_replans_are_the_same_on_one_and_two_threads():
    threads, results = torch.get_num_threads(), []
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            results.append(plan(six_seconds(), "trace", planner_options={"samples": 8, "steps": 5, "warm_steps": 3}))
    finally:
        torch.set_num_threads(threads)
    np.testing.assert_array_equal(results[0].plan_positions, results[1].plan_positions)
