"""The error type sits below every stage: the sampler, locked agents and asset checks raise it without
loading the pipeline module above them, and the pipeline's name for it is the same class."""
import subprocess
import sys


def test_stages_raise_pipeline_error_without_importing_the_pipeline():
    code = ("import sys, trace_pace_addon.trace.sampler, trace_pace_addon.locked, trace_pace_addon.assets_check; "
            "print('trace_pace_addon.pipeline' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_pipeline_re_exports_the_same_error():
    from trace_pace_addon import errors, pipeline
    from trace_pace_addon.assets_check import DamagedAsset
    from trace_pace_addon.locked import LockError
    from trace_pace_addon.trace.sampler import OptionError

    assert pipeline.PipelineError is errors.PipelineError
    assert pipeline.UNREADABLE is errors.UNREADABLE and pipeline.unreadable_asset is errors.unreadable_asset
    assert all(issubclass(e, pipeline.PipelineError) for e in (DamagedAsset, LockError, OptionError))
