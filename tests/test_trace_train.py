"""TRACE training on a small real ORCA-Maps sample cache (generated with the data package): the loss
falls, checkpoints resume where they stopped, the exported weights load with weights_only and plan."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from trace_pace_addon.data import orca_gen, samples
from trace_pace_addon.trace import train
from trace_pace_addon.trace.dataset import NO_MAP_FILL, SampleSet
from trace_pace_addon.trace.diffusion import unicycle_rollout

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def caches(tmp_path_factory):
    d = tmp_path_factory.mktemp("orca")
    orca_gen.generate("maps", 10, seed=3, out_dir=d / "scenes")
    return samples.extract_orca(d / "scenes", d / "samples_tiny")


def config(tmp_path, caches, steps):
    cfg = {"model": {"map_encoder": "light", "light_map_width": 8, "map_feature_dim": 8, "history_hidden": [32],
                     "history_dim": 16, "cond_hidden": [32], "cond_dim": 32, "unet_base": 8, "unet_mults": [1, 2, 2],
                     "groups": 4},
           "train": {"caches": [str(caches[0])], "out_dir": str(tmp_path / "run"), "batch_size": 32, "lr": 3e-3,
                     "ema_start": 5, "max_steps": steps, "log_every": 5, "checkpoint_minutes": 100, "seed": 1}}
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps(cfg))
    return path


def test_batches_have_pooled_maps_and_dropout(caches, tmp_path):
    data = SampleSet([caches[0]], map_resolution=56, crop_dir=tmp_path / "crops")
    b = data.batch(np.arange(16))
    assert b.raster.shape == (16, 2, 56, 56) and b.target.shape == (16, 52, 6)
    assert (b.raster[:, 0] < 1).any()  # obstacles reach some crops
    assert list((tmp_path / "crops").glob("*.npy"))  # pooled crops are kept for the next run
    g = torch.Generator().manual_seed(0)
    dropped = data.batch(np.arange(16), g, map_dropout=1.0, neighbour_dropout=1.0)
    assert (dropped.raster == NO_MAP_FILL).all() and (dropped.neigh_past == 0).all()
    torch.testing.assert_close(dropped.ego_past, b.ego_past)  # ego history is never dropped


def test_mirroring_reflects_history_future_and_map(caches, tmp_path):
    data = SampleSet([caches[0]], map_resolution=56, crop_dir=tmp_path / "crops")
    b = data.batch(np.arange(16))
    m = data.batch(np.arange(16), torch.Generator().manual_seed(0), mirror=1.0)
    flip = torch.tensor([1.0, -1.0, 1.0, -1.0, 1.0, 1.0, 1.0, 1.0])  # x, y, cos, sin, speed, l, w, available
    torch.testing.assert_close(m.ego_past, b.ego_past * flip)
    torch.testing.assert_close(m.neigh_past, b.neigh_past * flip)
    torch.testing.assert_close(m.raster, b.raster.flip(-2))
    assert (m.raster != b.raster).any()  # the crops are not symmetric, so the flip is seen
    # the mirrored target is the rollout of the mirrored actions: still a feasible unicycle walk
    mirrored_states = unicycle_rollout(m.target[..., 4:], m.speed0, 0.1)
    torch.testing.assert_close(mirrored_states, unicycle_rollout(b.target[..., 4:], b.speed0, 0.1)
                               * torch.tensor([1.0, -1.0, 1.0, -1.0, 1.0, -1.0]))
    torch.testing.assert_close(m.target, b.target * torch.tensor([1.0, -1.0, 1.0, -1.0, 1.0, -1.0]))
    half = data.batch(np.arange(16), torch.Generator().manual_seed(0), mirror=0.5)
    reflected = (half.target[:, :, 1] == -b.target[:, :, 1]).all(1) & (b.target[:, :, 1].abs().amax(1) > 0)
    assert 0 < int(reflected.sum()) < 16


def test_training_lowers_the_loss_resumes_and_exports(caches, tmp_path):
    cfg = config(tmp_path, caches, 60)
    assert train.main(["--config", str(cfg), "--max-steps", "30", "--export", str(tmp_path / "assets")]) == 0
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 30
    assert train.main(["--config", str(cfg), "--export", str(tmp_path / "assets")]) == 0
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 60 and len(ckpt["val_history"]) == 2
    losses = [l for _, l in ckpt["history"]]
    assert np.mean(losses[-3:]) < np.mean(losses[:3])
    log = (tmp_path / "run" / "train_log.txt").read_text()
    assert "resumed from" in log and (tmp_path / "run" / "loss_curve.png").stat().st_size > 0
    for name in ("trace.pt", "config.json", "command.txt", "train_log.txt", "loss_curve.png"):
        assert (tmp_path / "assets" / name).is_file()
    from trace_pace_addon.pipeline import plan
    from trace_pace_addon.scene import CrowdScene
    scene = CrowdScene.from_dict({"version": 1, "duration": 1.0, "agents": [{"id": "a", "position": [0, 0]}]})
    result = plan(scene, "trace", planner_options={"weights": tmp_path / "assets" / "trace.pt", "samples": 2, "steps": 2})
    assert result.plan_positions.shape == (1, 11, 2)


def test_fine_tuning_starts_from_given_weights_and_keeps_their_normalisation(caches, tmp_path):
    base = tmp_path / "base"
    base.mkdir()
    assert train.main(["--config", str(config(base, caches, 5)), "--export", str(base / "assets")]) == 0
    cfg = json.loads(config(tmp_path, caches, 0).read_text())
    cfg["train"].update(init_from=str(base / "assets" / "trace.pt"), caches=[str(caches[1])])  # another cache
    path = tmp_path / "fine.json"
    path.write_text(json.dumps(cfg))
    trainer = train.Trainer(train.TraceConfig.from_json(path), tmp_path / "run", None, "test")
    exported = torch.load(base / "assets" / "trace.pt", weights_only=True)
    for k, v in trainer.model.state_dict().items():
        torch.testing.assert_close(v, exported[k])
    assert trainer.cfg.norm_add == json.loads((base / "assets" / "config.json").read_text())["norm_add"]


def test_missing_cache_is_named(tmp_path):
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"train": {"caches": ["nowhere/samples_x_train.npz"]}}))
    with pytest.raises(FileNotFoundError, match="samples_x_train"):
        train.main(["--config", str(cfg)])


def test_training_starts_from_bundled_weights_without_a_run_folder(caches, tmp_path):
    """--init: a .pt state dict with its config.json beside it (e.g. assets/trace/mixed/trace.pt) is enough to
    go on training on a machine without runs/; resuming then takes the checkpoint and the config's rate."""
    base = tmp_path / "base"
    base.mkdir()
    assert train.main(["--config", str(config(base, caches, 5)), "--export", str(base / "assets")]) == 0
    info = json.loads((base / "assets" / "checkpoint_info.json").read_text())
    assert info["step"] == 5 and "ema_val_loss_per_dataset" in info
    cfg = config(tmp_path, caches, 3)  # no init_from, a fresh run folder
    trial = train.TraceConfig.from_json(cfg)
    trial.train.init_from = str(base / "assets" / "trace.pt")
    trainer = train.Trainer(trial, tmp_path / "trial", None, "t")
    assert trainer.best_val == info["ema_val_loss"]  # re-exports only once it beats the weights it started from
    assert train.main(["--config", str(cfg), "--init", str(base / "assets" / "trace.pt")]) == 0
    log = (tmp_path / "run" / "train_log.txt").read_text()
    assert "initialised from" in log
    # the first step started from the bundled weights: the checkpoint's model is close to them, not random
    exported = torch.load(base / "assets" / "trace.pt", weights_only=True)
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert ckpt["config"]["norm_add"] == json.loads((base / "assets" / "config.json").read_text())["norm_add"]
    k = next(k for k, v in exported.items() if v.is_floating_point() and v.numel() > 100)
    fresh = train.build_model(train.TraceConfig.from_json(base / "assets" / "config.json")).state_dict()[k]
    assert (ckpt["model"][k] - exported[k]).abs().mean() < (fresh - exported[k]).abs().mean()
    # resuming with a lower rate: the checkpoint wins over --init (which may be gone), the rate is the new one
    assert train.main(["--config", str(cfg), "--init", str(tmp_path / "gone.pt"), "--max-steps", "4",
                       "--lr", "1e-4"]) == 0
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 4 and ckpt["opt"]["param_groups"][0]["lr"] == 1e-4
    assert "learning rate 0.003 -> 0.0001" in (tmp_path / "run" / "train_log.txt").read_text()


def test_init_weights_need_their_config(caches, tmp_path):
    weights = tmp_path / "w" / "trace.pt"
    weights.parent.mkdir()
    torch.save({}, weights)
    with pytest.raises(FileNotFoundError, match="config.json"):
        train.main(["--config", str(config(tmp_path, caches, 1)), "--init", str(weights)])


def test_validation_reports_each_dataset(caches, tmp_path):
    trainer = train.Trainer(train.TraceConfig.from_json(config(tmp_path, caches, 1)), tmp_path / "run", None, "t")
    total, parts = trainer.validation_losses()
    assert list(parts) == trainer.val.names and np.isfinite(total)
    assert abs(total - trainer.validation_loss()) < 1e-6
    assert len(parts) == 1 and abs(total - parts[trainer.val.names[0]]) < 1e-5  # one validation cache here


def test_one_config_serves_every_leave_one_out_split(tmp_path):
    cfg = str(REPO / "configs" / "trace_eth_ucy.json")
    with pytest.raises(FileNotFoundError, match="samples_eth_ucy_nosuch_train.npz"):
        train.main(["--config", cfg, "--split", "nosuch", "--run-dir", str(tmp_path / "run")])
    with pytest.raises(SystemExit):  # the template needs a split, and a plain config takes none
        train.main(["--config", cfg])
    with pytest.raises(SystemExit):
        train.main(["--config", str(REPO / "configs" / "trace_orca.json"), "--split", "eth"])
