"""A bundled file that exists but is damaged gives one line naming it (not a traceback from torch or numpy)."""
import shutil

import numpy as np
import pytest

from trace_pace_addon.motion.database import DEFAULT_PATH, load_database
from trace_pace_addon.pace.follow import DEFAULT_POLICY
from trace_pace_addon.pace.train import load_policy
from trace_pace_addon.pace.value import load_value
from trace_pace_addon.pipeline import PipelineError
from trace_pace_addon.trace.planner import DEFAULT_WEIGHTS_FILE, load_model


def _damaged(tmp_path, source, name, how):
    path = tmp_path / name
    data = source.read_bytes()
    path.write_bytes({"truncated": data[: len(data) // 2], "empty": b"", "flipped": data[:200] + b"\x00" * 64
                      + data[264:]}[how])
    return path


@pytest.mark.parametrize("how", ["truncated", "empty", "flipped"])
def test_damaged_trace_weights_are_named(tmp_path, how):
    shutil.copy(DEFAULT_WEIGHTS_FILE.with_name("config.json"), tmp_path / "config.json")
    path = _damaged(tmp_path, DEFAULT_WEIGHTS_FILE, "trace.pt", how)
    with pytest.raises(PipelineError, match="TRACE weights .*trace.pt.* cannot be read"):
        load_model(path)


def test_a_mismatched_trace_config_is_named(tmp_path):
    shutil.copy(DEFAULT_WEIGHTS_FILE, tmp_path / "trace.pt")
    (tmp_path / "config.json").write_text('{"model": {"hidden": 3}}')
    with pytest.raises(PipelineError, match="cannot be read"):
        load_model(tmp_path / "trace.pt")


@pytest.mark.parametrize("how", ["truncated", "empty"])
def test_damaged_motion_database_is_named(tmp_path, how):
    path = _damaged(tmp_path, DEFAULT_PATH, "motion_db.npz", how)
    with pytest.raises(PipelineError, match="motion database .*motion_db.npz.* cannot be read"):
        load_database(path)


def test_a_motion_database_without_its_keys_is_named(tmp_path):
    path = tmp_path / "motion_db.npz"
    np.savez(path, quats=np.zeros((3, 24, 4)))
    with pytest.raises(PipelineError, match="motion database"):
        load_database(path)


@pytest.mark.parametrize("how", ["truncated", "empty"])
def test_damaged_physics_files_are_named(tmp_path, how):
    with pytest.raises(PipelineError, match="physics policy .*tracker.pt.* cannot be read"):
        load_policy(_damaged(tmp_path, DEFAULT_POLICY, "tracker.pt", how))
    with pytest.raises(PipelineError, match="task value .*value.pt.* cannot be read"):
        load_value(_damaged(tmp_path, DEFAULT_POLICY.with_name("value.pt"), "value.pt", how))
