"""A bundled file that exists but is damaged gives one line naming it (not a traceback from torch or numpy),
and its checksum in assets/CHECKSUMS.sha256 catches damage that would still load."""
import hashlib
import os
import shutil

import numpy as np
import torch
import pytest

from trace_pace_addon import assets_check
from trace_pace_addon.motion.database import DEFAULT_PATH, load_database
from trace_pace_addon.pace.follow import DEFAULT_POLICY, load_tracker
from trace_pace_addon.pace.train import load_policy
from trace_pace_addon.pace.value import load_value
from trace_pace_addon.pipeline import PipelineError, make_planner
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


# ---------------------------------------------------------------- checksums (issue 14: a flipped bit still loads)


def test_the_manifest_matches_every_bundled_file():
    """CI catches a bundled file changed without `assets --update-checksums` (or a bundle step that forgot it)."""
    assert assets_check.check_all() == []
    listed = set(assets_check.read_manifest())
    assert listed == {p.relative_to(assets_check.ASSETS).as_posix() for p in assets_check.bundled_files(assets_check.ASSETS)}
    assert {"trace/trace.pt", "trace/config.json", "motion/motion_db.npz", "pace/tracker.pt", "pace/value.pt"} <= listed


def _flip_bits(path, count=64):
    """`count` single-bit flips spread over the file's second half (tensor data: torch still loads it)."""
    data = bytearray(path.read_bytes())
    for k in range(count):
        data[len(data) // 2 + k * (len(data) // (2 * count + 1))] ^= 1 << (k % 8)
    path.write_bytes(bytes(data))


@pytest.fixture
def bundled_copy(tmp_path, monkeypatch):
    """A copy of the bundled files loaders read, as the product's assets folder, with its own manifest."""
    root = tmp_path / "assets"
    for source in (DEFAULT_WEIGHTS_FILE, DEFAULT_WEIGHTS_FILE.with_name("config.json"), DEFAULT_PATH, DEFAULT_POLICY,
                   DEFAULT_POLICY.with_name("value.pt")):
        target = root / source.relative_to(assets_check.ASSETS)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(source, target)
    assets_check.update_checksums(root=root)
    monkeypatch.setattr(assets_check, "ASSETS", root)
    return root


def _refused(call, rel):
    with pytest.raises(assets_check.DamagedAsset) as info:
        call()
    msg = str(info.value)
    assert "\n" not in msg and "damaged" in msg and rel in msg
    assert f"checkout -- assets/{rel}`" in msg and "reinstall the extension" in msg
    return msg


def test_flipped_bits_in_a_bundled_file_are_refused_by_its_loader(bundled_copy):
    weights = bundled_copy / "trace" / "trace.pt"
    make_planner("trace", {"weights": str(weights)})  # intact copies load
    load_value(bundled_copy / "pace" / "value.pt")
    _flip_bits(weights)
    torch.load(weights, weights_only=True)  # what the checksum is for: torch alone accepts the damaged weights
    _refused(lambda: make_planner("trace", {"weights": str(weights)}), "trace/trace.pt")
    _refused(lambda: load_model(weights), "trace/trace.pt")  # the evaluation's and training --init's way in
    for rel, load in (("motion/motion_db.npz", load_database), ("pace/tracker.pt", load_tracker),
                      ("pace/value.pt", load_value)):
        _flip_bits(bundled_copy / rel)
        _refused(lambda: load(bundled_copy / rel), rel)


def test_a_changed_trace_config_is_refused(bundled_copy):
    config = bundled_copy / "trace" / "config.json"
    config.write_text(config.read_text().replace('"samples"', '"samples" ', 1) + " ")
    _refused(lambda: make_planner("trace", {"weights": str(bundled_copy / "trace" / "trace.pt")}), "trace/config.json")


def test_the_cli_reports_a_damaged_bundled_file_in_one_line(bundled_copy, tmp_path, capsys):
    from trace_pace_addon import cli
    scene = tmp_path / "scene.json"
    scene.write_text('{"version": 1, "duration": 1.0, "agents": [{"id": "a", "position": [0, 0]}]}')
    _flip_bits(bundled_copy / "trace" / "trace.pt")
    rc = cli.main(["plan", str(scene), "--planner", "trace", "--weights", str(bundled_copy / "trace" / "trace.pt"),
                   "--out", str(tmp_path / "r.npz")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and "trace.pt" in err and "git -C" in err
    assert not (tmp_path / "r.npz").exists()


def test_a_bundled_file_without_a_checksum_is_refused(bundled_copy):
    extra = bundled_copy / "trace" / "mine" / "trace.pt"
    extra.parent.mkdir()
    shutil.copy(bundled_copy / "trace" / "trace.pt", extra)
    with pytest.raises(assets_check.DamagedAsset, match="has no checksum.*--update-checksums"):
        assets_check.verify_asset(extra)


def test_a_users_own_file_needs_no_checksum(bundled_copy, tmp_path):
    mine = tmp_path / "mine" / "tracker.pt"
    mine.parent.mkdir()
    shutil.copy(DEFAULT_POLICY, mine)
    _flip_bits(mine)
    assets_check.verify_asset(mine)  # outside assets/: the user's responsibility, no error


def test_updating_one_folder_keeps_the_other_entries(bundled_copy, tmp_path):
    nested = bundled_copy / "pace" / "older" / "config.json"  # another bundle below the updated folder
    nested.parent.mkdir()
    nested.write_text("{}")
    assets_check.update_checksums(root=bundled_copy)
    before = assets_check.read_manifest(bundled_copy)
    _flip_bits(bundled_copy / "pace" / "tracker.pt")  # as a new bundle would rewrite it
    nested.write_text('{"damaged": 1}')
    (bundled_copy / "pace" / ".tracker.pt.x.part.pt").write_bytes(b"half-written")
    assert assets_check.update_checksums(bundled_copy / "pace") == bundled_copy / assets_check.MANIFEST
    after = assets_check.read_manifest(bundled_copy)
    assert set(after) == set(before)
    assert after["pace/tracker.pt"] != before["pace/tracker.pt"]
    assert {k: v for k, v in after.items() if k != "pace/tracker.pt"} == \
        {k: v for k, v in before.items() if k != "pace/tracker.pt"}
    problems = assets_check.check_all(bundled_copy)
    assert len(problems) == 1 and "older/config.json" in problems[0] and "damaged" in problems[0]
    assert assets_check.update_checksums(tmp_path / "elsewhere") is None  # a bundle outside assets/ has no manifest


def test_a_file_is_hashed_once_per_version(bundled_copy, monkeypatch):
    path = bundled_copy / "pace" / "value.pt"
    calls = []
    real = hashlib.sha256
    monkeypatch.setattr(assets_check, "_digests", {})  # forget the fixture's own hashing
    monkeypatch.setattr(assets_check.hashlib, "sha256", lambda: calls.append(1) or real())
    for _ in range(3):
        assets_check.verify_asset(path)
    assert len(calls) == 1
    _flip_bits(path)
    os.utime(path, ns=(path.stat().st_atime_ns, path.stat().st_mtime_ns + 1_000_000))
    with pytest.raises(assets_check.DamagedAsset):
        assets_check.verify_asset(path)
    assert len(calls) == 2


def test_pace_bundle_records_its_files_in_the_manifest(bundled_copy, tmp_path, monkeypatch):
    """`train pace --bundle` rewrites tracker.pt and config.json; the tracker it wrote must load afterwards."""
    import json

    from trace_pace_addon.pace import train
    from trace_pace_addon.pace.policy import ActorCritic

    run = tmp_path / "run"
    run.mkdir()
    train.export_policy(ActorCritic(4, 2, (8,)), run / "policy.pt",
                        {"assist": 0.5, "samples": 100, "hours": 0.1, "train_config": json.dumps({"lr": 1e-4})})
    (run / "progress.csv").write_text("epoch,samples,assist_force_mean,falls_per_10s\n1,100,20.0,0.5\n")
    monkeypatch.setattr(train, "calibrate_assist", lambda policy, level, **_: {"level": level, "tried": []})  # no rollouts
    monkeypatch.setattr(train, "plot_progress", lambda log, png: png)
    train.bundle(run, bundled_copy / "pace")
    load_tracker(bundled_copy / "pace" / "tracker.pt")
    assert assets_check.check_all(bundled_copy) == []


def test_trace_export_records_its_files_in_the_manifest(bundled_copy, tmp_path):
    """`train trace --export assets/trace` rewrites trace.pt and config.json; the planner must accept them."""
    from types import SimpleNamespace

    from trace_pace_addon.trace.config import TraceConfig
    from trace_pace_addon.trace.train import Trainer

    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(bundled_copy / "trace" / "trace.pt", run / "best_ema.pt")
    (run / "loss_curve.png").write_bytes(b"png")
    (run / "train_log.txt").write_text("log\n")
    trainer = object.__new__(Trainer)  # only what export() reads: no data, no training
    config = TraceConfig.from_json(bundled_copy / "trace" / "config.json")
    config.train.lr *= 2  # a retrained model's config differs from the bundled one
    vars(trainer).update(export_dir=bundled_copy / "trace", run_dir=run, cfg=config, command="train trace",
                         best_step=1, best_val=0.5, val_parts=[], best_elapsed=60.0, data=SimpleNamespace(names=[]))
    trainer.export()
    make_planner("trace", {"weights": str(bundled_copy / "trace" / "trace.pt")})
    assert assets_check.check_all(bundled_copy) == []


def test_the_assets_command_checks_and_updates(bundled_copy, capsys):
    from trace_pace_addon import cli
    assert cli.main(["assets", "--check"]) == 0
    _flip_bits(bundled_copy / "pace" / "value.pt")
    assert cli.main(["assets", "--check"]) == 1
    assert "pace/value.pt" in capsys.readouterr().out
    assert cli.main(["assets", "--update-checksums"]) == 0  # the user changed it on purpose
    assert cli.main(["assets", "--check"]) == 0


def test_pace_value_training_records_its_file_in_the_manifest(bundled_copy):
    """`train pace-value --out assets/pace/value.pt` rewrites value.pt; it must load afterwards."""
    from trace_pace_addon.pace import value

    out = bundled_copy / "pace" / "value.pt"
    before = assets_check.file_digest(out)
    assert value.main(["--policy", str(bundled_copy / "pace" / "tracker.pt"), "--out", str(out),
                       "--steps", "400", "--envs", "2", "--terrain-tiles", "0", "--crowd", "2",
                       "--crowd-clearances", "0.3"]) == 0
    assert assets_check.file_digest(out) != before
    assert load_value(out).others  # fitted on a crowd world too: it reads the other agents
    assert assets_check.check_all(bundled_copy) == []
