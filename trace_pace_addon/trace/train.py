"""`python -m trace_pace_addon train trace --config FILE`: train TRACE on sample caches.

Adam at a constant rate, an EMA copy, a checkpoint every few minutes (atomic, resumed automatically
when the run folder already has one), a held-out validation loss on the EMA weights, a log and a
loss-curve PNG. `--export DIR` copies the best EMA weights with their config and log to DIR
(assets/trace) whenever the validation loss improves.
"""
from __future__ import annotations

import argparse
import copy
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from .config import TraceConfig
from .dataset import SampleSet
from ..data.stats import compute_stats
from .diffusion import Normaliser, Schedule
from .model import TraceModel, parameter_count

VAL_SAMPLES = 1024


def build_model(cfg: TraceConfig) -> TraceModel:
    return TraceModel(cfg.model, Normaliser.from_lists(cfg.norm_add, cfg.norm_div))


def diffusion_loss(model: TraceModel, schedule: Schedule, batch, t: torch.Tensor, noise: torch.Tensor,
                   per_sample: bool = False) -> torch.Tensor:
    """MSE between the rollout of the predicted clean actions and the ground-truth 6-D future, normalised
    (one number, or one per sample with `per_sample`)."""
    nm = model.normaliser
    x0 = nm.norm_actions(batch.target[..., 4:])
    x_t = schedule.q_sample(x0, t, noise)
    cond, map_features = model.context(batch.ego_past, batch.neigh_past, batch.raster)
    pred = model(x_t, t, batch.speed0, cond, map_features)
    states = model.states(pred, batch.speed0)
    err = (nm.norm(states) - nm.norm(batch.target)) ** 2
    return err.mean(dim=(1, 2)) if per_sample else err.mean()


class Trainer:
    def __init__(self, cfg: TraceConfig, run_dir: Path, export_dir: Optional[Path], command: str):
        self.cfg, self.run_dir, self.export_dir, self.command = cfg, run_dir, export_dir, command
        tc = cfg.train
        torch.set_num_threads(tc.threads)
        train_paths = [Path(p) for p in tc.caches]
        res = cfg.model.light_map_resolution if cfg.model.map_encoder == "light" else None
        crop_dir = run_dir.parent / "crops"
        self.data = SampleSet(train_paths, map_resolution=res, crop_dir=crop_dir)
        val_paths = [p.with_name(p.name.replace("_train", "_val")) for p in train_paths]
        val_paths = [p for p in val_paths if p.is_file()]
        self.val = SampleSet(val_paths, map_resolution=res, crop_dir=crop_dir) if val_paths else None
        init = Path(tc.init_from) if tc.init_from else None
        if init is not None and self.checkpoint_path.is_file():
            init = None  # resuming: the checkpoint replaces the initial weights (which may be gone)
        if init is not None:
            if not init.with_name("config.json").is_file():
                raise FileNotFoundError(f"init weights {init}: no config.json beside them (its normalisation is needed)")  # fine-tuning keeps the normalisation the weights were trained with
            base = TraceConfig.from_json(init.with_name("config.json"))
            cfg.norm_add, cfg.norm_div = base.norm_add, base.norm_div
        if cfg.norm_add is None:
            add, div = compute_stats(self.data.targets().numpy())
            cfg.norm_add, cfg.norm_div = add.tolist(), div.tolist()
        self.schedule = Schedule.from_config(cfg.diffusion)
        torch.manual_seed(tc.seed)
        self.model = build_model(cfg)
        if init is not None:
            from ..assets_check import verify_asset
            verify_asset(init)  # --init assets/trace/...: a damaged bundle must not seed a run
            state = torch.load(init, weights_only=True)
            self.model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
        self.ema = copy.deepcopy(self.model).requires_grad_(False)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=tc.lr)
        self.rng = np.random.default_rng(tc.seed)
        self.gen = torch.Generator().manual_seed(tc.seed)
        self.step, self.history, self.best_val = 0, [], float("inf")
        self.val_history: list[tuple[int, float]] = []
        self.val_parts: list[tuple[int, dict]] = []  # per-dataset EMA validation losses
        self.best_step = 0
        self.best_elapsed: Optional[float] = 0.0  # training seconds at the best step (None: not recorded)
        self.init_from = str(init) if init is not None else None
        self.elapsed = 0.0  # training seconds over all sessions
        info = init.with_name("checkpoint_info.json") if init is not None else None
        if info is not None and info.is_file():  # going on from exported weights: beat them before re-exporting
            meta = json.loads(info.read_text())
            if meta.get("training_caches") == self.data.names and meta.get("ema_val_loss") is not None:
                self.best_val = float(meta["ema_val_loss"])

    # ------------------------------------------------------------ checkpoints

    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / "checkpoint.pt"

    def save(self) -> None:
        state = {"model": self.model.state_dict(), "ema": self.ema.state_dict(), "opt": self.opt.state_dict(),
                 "step": self.step, "history": self.history, "val_history": self.val_history,
                 "best_val": self.best_val, "best_step": self.best_step, "best_elapsed": self.best_elapsed,
                 "val_parts": json.dumps(self.val_parts), "elapsed": self.elapsed, "config": self.cfg.to_dict(),
                 "rng": json.dumps(self.rng.bit_generator.state), "gen": self.gen.get_state()}
        tmp = self.checkpoint_path.with_suffix(".part")
        torch.save(state, tmp)
        tmp.replace(self.checkpoint_path)

    def resume(self) -> bool:
        if not self.checkpoint_path.is_file():
            return False
        state = torch.load(self.checkpoint_path, weights_only=True)
        self.cfg.norm_add, self.cfg.norm_div = state["config"]["norm_add"], state["config"]["norm_div"]
        self.model = build_model(self.cfg)
        self.model.load_state_dict(state["model"])
        self.ema = copy.deepcopy(self.model).requires_grad_(False)
        self.ema.load_state_dict(state["ema"])
        self.opt = torch.optim.Adam(self.model.parameters(), lr=self.cfg.train.lr)
        self.opt.load_state_dict(state["opt"])
        for group in self.opt.param_groups:  # the config's rate wins over the saved one (lowering it on resume)
            if group["lr"] != self.cfg.train.lr:
                self.log(f"learning rate {group['lr']:g} -> {self.cfg.train.lr:g} (from the config)")
            group["lr"] = self.cfg.train.lr
        self.step, self.history = state["step"], state["history"]
        self.val_history = [tuple(v) for v in state["val_history"]]
        self.best_val, self.elapsed = state["best_val"], state["elapsed"]
        self.val_parts = [tuple(v) for v in json.loads(state.get("val_parts", "[]"))]
        self.best_step = int(state["best_step"]) if "best_step" in state else \
            (min(self.val_history, key=lambda v: v[1])[0] if self.val_history else 0)
        self.best_elapsed = state.get("best_elapsed")
        self.rng.bit_generator.state = json.loads(state["rng"])
        self.gen.set_state(state["gen"])
        return True

    # ------------------------------------------------------------ training

    def train_step(self) -> float:
        tc = self.cfg.train
        idx = self._draw(tc.batch_size)
        batch = self.data.batch(idx, self.gen, tc.map_dropout, tc.neighbour_dropout, tc.mirror)
        t = torch.randint(0, self.schedule.train_steps, (len(idx),), generator=self.gen)
        noise = torch.randn(len(idx), self.cfg.model.horizon, 2, generator=self.gen)
        self.model.train()
        loss = diffusion_loss(self.model, self.schedule, batch, t, noise)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.step += 1
        self._update_ema()
        return loss.item()

    def _draw(self, n: int) -> np.ndarray:
        weights = self.cfg.train.cache_weights
        if weights is None:
            return self.rng.integers(0, len(self.data), n)
        off = self.data.offsets
        p = np.asarray(weights, dtype=np.float64) / np.sum(weights)
        k = self.rng.choice(len(p), n, p=p)
        return off[k] + (self.rng.random(n) * (off[k + 1] - off[k])).astype(np.int64)

    @torch.no_grad()
    def _update_ema(self) -> None:
        tc = self.cfg.train
        decay = tc.ema_decay if self.step >= tc.ema_start else 0.0  # before the start the EMA tracks the model
        for e, m in zip(self.ema.state_dict().values(), self.model.state_dict().values()):
            if e.dtype.is_floating_point:
                e.mul_(decay).add_(m, alpha=1 - decay)
            else:
                e.copy_(m)

    @torch.no_grad()
    def validation_loss(self) -> float:
        """EMA loss on a fixed set of validation samples, noise levels and noise (comparable across runs)."""
        return self.validation_losses()[0]

    @torch.no_grad()
    def validation_losses(self) -> tuple[float, dict]:
        """The validation loss over all validation caches and, per cache, the mean over its samples in the
        same fixed set (so overfitting to one dataset shows even when the total barely moves)."""
        if self.val is None:
            return float("nan"), {}
        g = torch.Generator().manual_seed(1234)
        n = min(VAL_SAMPLES, len(self.val))
        idx = np.random.default_rng(1234).choice(len(self.val), n, replace=False)
        self.ema.eval()
        per = np.zeros(n)
        for start in range(0, n, 256):
            sel = idx[start:start + 256]
            batch = self.val.batch(sel)
            t = torch.randint(0, self.schedule.train_steps, (len(sel),), generator=g)
            noise = torch.randn(len(sel), self.cfg.model.horizon, 2, generator=g)
            # the batch is grouped by cache in order, so sort the indices to match it
            order = np.concatenate([np.flatnonzero((sel >= self.val.offsets[k]) & (sel < self.val.offsets[k + 1]))
                                    for k in range(len(self.val.offsets) - 1)])
            per[start + order] = diffusion_loss(self.ema, self.schedule, batch, t, noise, per_sample=True).numpy()
        parts = {}
        for k, name in enumerate(self.val.names):
            mask = (idx >= self.val.offsets[k]) & (idx < self.val.offsets[k + 1])
            if mask.any():
                parts[name] = float(per[mask].mean())
        return float(per.mean()), parts

    def run(self, max_minutes: Optional[float]) -> None:
        tc = self.cfg.train
        log = self.log
        log(f"model: {parameter_count(self.model):,} parameters ({self.cfg.model.map_encoder} map encoder, "
            f"U-Net base {self.cfg.model.unet_base} x {tuple(self.cfg.model.unet_mults)}); "
            f"{len(self.data):,} training samples from {', '.join(self.data.names)}")
        start = time.monotonic()
        last_ckpt = start
        window, window_start, window_steps = [], time.monotonic(), 0
        while self.step < tc.max_steps:
            window.append(self.train_step())
            window_steps += 1
            now = time.monotonic()
            if self.step % tc.log_every == 0:
                rate = window_steps / (now - window_start)
                self.history.append((self.step, float(np.mean(window))))
                log(f"step {self.step} loss {np.mean(window):.4f} {rate:.2f} steps/s")
                window, window_start, window_steps = [], now, 0
            out_of_time = max_minutes is not None and now - start > 60 * max_minutes
            if now - last_ckpt > 60 * tc.checkpoint_minutes or out_of_time or self.step >= tc.max_steps:
                self.elapsed += now - last_ckpt
                last_ckpt = now
                self.checkpoint()
                if out_of_time:
                    log(f"stopping after {max_minutes} minutes (resume by running the same command)")
                    return

    def checkpoint(self) -> None:
        val, parts = self.validation_losses()
        self.val_history.append((self.step, val))
        self.val_parts.append((self.step, parts))
        improved = val < self.best_val
        if improved:
            self.best_val, self.best_step, self.best_elapsed = val, self.step, self.elapsed
            torch.save(self.ema.state_dict(), self.run_dir / "best_ema.pt")
            self.cfg.to_json(self.run_dir / "config.json")
        self.save()
        self.plot()
        self.log(f"checkpoint at step {self.step} ({self.elapsed / 60:.1f} min trained): "
                 f"EMA val loss {val:.4f}{' (best)' if improved else ''}"
                 + (" [" + ", ".join(f"{k} {v:.4f}" for k, v in parts.items()) + "]" if len(parts) > 1 else ""))
        if improved and self.export_dir is not None:
            self.export()

    def export(self) -> None:
        d = self.export_dir
        d.mkdir(parents=True, exist_ok=True)
        sd = torch.load(self.run_dir / "best_ema.pt", weights_only=True)
        tmp = d / "trace.pt.part"
        torch.save(sd, tmp)
        tmp.replace(d / "trace.pt")
        self.cfg.to_json(d / "config.json")
        (d / "command.txt").write_text(self.command + "\n")
        shutil.copyfile(self.run_dir / "loss_curve.png", d / "loss_curve.png")
        shutil.copyfile(self.run_dir / "train_log.txt", d / "train_log.txt")
        (d / "checkpoint_info.json").write_text(json.dumps(
            {"step": self.best_step, "ema_val_loss": self.best_val,
             "ema_val_loss_per_dataset": next((p for s, p in self.val_parts if s == self.best_step), {}),
             "initialised_from": self.cfg.train.init_from, "minutes_trained": None if self.best_elapsed is None else round(self.best_elapsed / 60, 1),
             "training_caches": self.data.names}, indent=2))
        from ..assets_check import update_checksums
        update_checksums(d)  # an export into assets/ passes verify_asset on load

    def plot(self) -> None:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        if self.history:
            s, v = zip(*self.history)
            ax.plot(s, v, label="train (batch mean)", lw=0.8)
        if self.val_history:
            s, v = zip(*self.val_history)
            ax.plot(s, v, "o-", label="validation (EMA)")
        names = sorted({k for _, p in self.val_parts for k in p})
        if len(names) > 1:
            for name in names:
                pts = [(s, p[name]) for s, p in self.val_parts if name in p]
                ax.plot(*zip(*pts), ".--", lw=0.8, label=f"val {name}")
        ax.set_yscale("log")
        ax.set_xlabel("step")
        ax.set_ylabel("normalised 6-D MSE")
        ax.legend()
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(self.run_dir / "loss_curve.png", dpi=100)
        plt.close(fig)

    def log(self, message: str) -> None:
        line = f"{time.strftime('%Y-%m-%d %H:%M:%S')} {message}"
        print(line, flush=True)
        with open(self.run_dir / "train_log.txt", "a") as f:
            f.write(line + "\n")


def main(argv: Optional[list[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m trace_pace_addon train trace",
                                description="Train TRACE on sample caches; re-running resumes the last checkpoint.")
    p.add_argument("--config", required=True, help="TRACE config JSON (configs/trace_orca.json)")
    p.add_argument("--run-dir", help="checkpoint/log folder (default: the config's train.out_dir)")
    p.add_argument("--max-minutes", type=float, help="stop (with a checkpoint) after this many minutes")
    p.add_argument("--max-steps", type=int, help="override train.max_steps")
    p.add_argument("--init", help="start from these weights (a .pt state dict with its config.json beside it, "
                   "e.g. assets/trace/mixed/trace.pt) when the run folder has no checkpoint; overrides train.init_from")
    p.add_argument("--lr", type=float, help="override train.lr (also applied when resuming)")
    p.add_argument("--export", help="copy the best EMA weights, config and log here (e.g. assets/trace)")
    p.add_argument("--split", help="fill '{split}' in the config's caches and out_dir (one config, one run per "
                   "ETH/UCY leave-one-out split: eth, hotel, univ, zara1, zara2)")
    args = p.parse_args(argv)
    cfg = TraceConfig.from_json(args.config)
    templated = any("{split}" in c for c in cfg.train.caches + [cfg.train.out_dir])
    if templated != (args.split is not None):
        p.error(f"{args.config}: --split is needed exactly when the config's caches or out_dir contain '{{split}}'")
    if args.split is not None:
        cfg.train.caches = [c.replace("{split}", args.split) for c in cfg.train.caches]
        cfg.train.out_dir = cfg.train.out_dir.replace("{split}", args.split)
    if args.max_steps is not None:
        cfg.train.max_steps = args.max_steps
    if args.init is not None:
        cfg.train.init_from = args.init
    if args.lr is not None:
        cfg.train.lr = args.lr
    missing = [c for c in cfg.train.caches if not Path(c).is_file()]
    if missing:
        raise FileNotFoundError(f"training cache(s) not found: {', '.join(missing)} (see docs/data_format.md)")
    run_dir = Path(args.run_dir or cfg.train.out_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    command = "python -m trace_pace_addon train trace " + " ".join(argv if argv is not None else sys.argv[1:])
    trainer = Trainer(cfg, run_dir, Path(args.export) if args.export else None, command)
    if trainer.resume():
        trainer.log(f"resumed from {trainer.checkpoint_path} at step {trainer.step} (lr {cfg.train.lr:g}, "
                    f"best EMA val loss {trainer.best_val:.4f} at step {trainer.best_step})")
        export = trainer.export_dir
        if export is not None and not (export / "trace.pt").is_file() and (run_dir / "best_ema.pt").is_file():
            trainer.export()  # the export folder is new: give it the best weights so far
    elif trainer.init_from is not None:
        trainer.log(f"initialised from {trainer.init_from}")
    trainer.run(args.max_minutes)
    return 0


if __name__ == "__main__":
    sys.exit(main())
