"""The panel's sampler options (Solver, Eta, Guidance Scale, Warm-Start Steps) reach the engine worker's command
line, with bpy."""
from blender_session import CAPTURE, run_bpy


def test_panel_sampler_options_reach_the_worker(tmp_path):
    run_bpy(CAPTURE + '''
settings.planner = 'trace'

def job_args():
    jobs._EngineJob(bpy.context, False).discard()
    return seen[-1]

args = job_args()
assert settings.solver == 'auto' and settings.warm_steps == 0, (settings.solver, settings.warm_steps)
assert not {"--solver", "--eta", "--guidance-scale", "--warm-steps"} & set(args), args  # the engine's defaults
settings.solver, settings.eta, settings.guidance_scale, settings.warm_steps = 'ddim', 0.25, 0.75, 5
args = job_args()
i = args.index("--solver")
assert args[i:i + 8] == ["--solver", "ddim", "--eta", "0.25", "--guidance-scale", "0.75", "--warm-steps", "5"], args
options = cli.planner_options(worker.build_parser().parse_args(args))
assert (options["solver"], options["eta"], options["guidance_scale"], options["warm_steps"]) == ("ddim", 0.25, 0.75, 5)
print("OK")
''', tmp_path)
