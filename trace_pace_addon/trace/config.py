"""TRACE configuration: plain dataclasses that round-trip through JSON (configs/trace_*.json, checkpoints).

Defaults are the reference implementation's numbers; `cpu_small()` is the CPU-friendly preset that the
bundled model is trained with (light map encoder, narrower denoiser), and is measured against the faithful one.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Optional

HISTORY_FRAMES = 31  # 30 past + current, 10 Hz
HORIZON = 52  # 5.2 s at 10 Hz; divisible by 4 so the U-Net halves it twice
DT = 0.1
STATE_DIM = 6  # x, y, speed, heading, acceleration, yaw rate
ACTION_DIM = 2


@dataclass
class ModelConfig:
    history_frames: int = HISTORY_FRAMES
    horizon: int = HORIZON
    dt: float = DT
    map_channels: int = 2
    map_encoder: str = "resnet18"  # faithful; "light" = pooled crop + small CNN (CPU-friendly)
    light_map_resolution: int = 56  # the light encoder reads the 224 crop average-pooled to this size
    light_map_width: int = 32
    map_feature_dim: int = 32  # channels of the 56x56 feature grid read by the grid query
    history_hidden: tuple = (248, 128, 128)
    history_dim: int = 128
    cond_hidden: tuple = (256, 256, 256, 256)
    cond_dim: int = 256
    time_dim: int = 32
    unet_base: int = 32
    unet_mults: tuple = (2, 4, 8)
    kernel_size: int = 5
    groups: int = 8


@dataclass
class DiffusionConfig:
    steps: int = 100
    cosine_s: float = 0.008
    max_beta: float = 0.999


@dataclass
class TrainConfig:
    caches: list = field(default_factory=list)  # sample-cache paths (see docs/data_format.md)
    cache_weights: Optional[list] = None  # chance of drawing from each cache; None = by cache size
    init_from: Optional[str] = None  # start from these weights (a config.json beside them gives the stats)
    out_dir: str = "runs/trace_orca"
    batch_size: int = 400
    lr: float = 2e-4
    ema_decay: float = 0.995
    ema_start: int = 2000
    max_steps: int = 40000
    checkpoint_minutes: float = 3.0
    log_every: int = 20
    map_dropout: float = 0.1
    neighbour_dropout: float = 0.1
    mirror: float = 0.0  # chance of reflecting a training sample across its heading axis (augmentation)
    seed: int = 0
    threads: int = 1


@dataclass
class TraceConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    # per-dimension normalisation of the 6-D future (x + add) / div; filled from the training set
    norm_add: Optional[list] = None
    norm_div: Optional[list] = None

    def to_dict(self) -> dict:
        return asdict(self)

    def to_json(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def from_dict(cls, d: dict) -> "TraceConfig":
        d = dict(d)
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"trace config: unknown field(s) {', '.join(sorted(unknown))}")
        return cls(model=_build(ModelConfig, d.get("model", {}), "model"),
                   diffusion=_build(DiffusionConfig, d.get("diffusion", {}), "diffusion"),
                   train=_build(TrainConfig, d.get("train", {}), "train"),
                   norm_add=d.get("norm_add"), norm_div=d.get("norm_div"))

    @classmethod
    def from_json(cls, path: str | Path) -> "TraceConfig":
        return cls.from_dict(json.loads(Path(path).read_text()))


def _build(kind, values: dict[str, Any], where: str):
    names = {f.name: f for f in fields(kind)}
    unknown = set(values) - set(names)
    if unknown:
        raise ValueError(f"trace config.{where}: unknown field(s) {', '.join(sorted(unknown))}")
    out = kind()
    for k, v in values.items():
        default = getattr(out, k)
        setattr(out, k, tuple(v) if isinstance(default, tuple) else v)
    return out


def cpu_small() -> ModelConfig:
    """The CPU preset: light map encoder and a denoiser with base 16, multipliers (1, 2, 4)."""
    return ModelConfig(map_encoder="light", unet_base=16, unet_mults=(1, 2, 4))
