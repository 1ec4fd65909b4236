"""Training batches from the sample caches (docs/data_format.md): tensors in memory, map crops per sample.

Caches are read with allow_pickle=False. Neighbour histories are kept as float16 (they dominate memory)
and widened per batch. Map crops come from the per-scene world rasters via maps.crop_batch_torch: on the
fly at 224x224 for the faithful encoder, or, for the light encoder, once per sample average-pooled to its
resolution and kept (a sample's crop never changes; cutting 224x224 crops costs more than a CPU
training step). Pooled crops are stored next to the run as .npy so a resumed run does not recompute them.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from .. import maps
from ..data.features import MODEL_NEIGHBOURS
from ..data.stats import future_states

NO_MAP_FILL = 0.5  # the value a dropped (or absent) map is filled with
_HISTORY_ODD = [1, 3]  # history features that change sign under y -> -y: y, sin psi
_STATE_ODD = [1, 3, 5]  # 6-D states: y, psi, omega


@dataclass
class Batch:
    ego_past: torch.Tensor  # (B, 31, 8)
    neigh_past: torch.Tensor  # (B, M, 31, 8)
    raster: torch.Tensor  # (B, 2, 224, 224)
    speed0: torch.Tensor  # (B,)
    target: torch.Tensor  # (B, 52, 6) metric x, y, v, psi, a, omega


class _Cache:
    def __init__(self, path: Path, max_neighbours: int, map_resolution: Optional[int], crop_dir: Optional[Path]):
        with np.load(path, allow_pickle=False) as z:
            self.name = str(z["dataset"])
            self.dt = float(z["dt"])
            self.ego_past = torch.from_numpy(z["ego_past"].astype(np.float32))
            neigh = z["neigh_past"][:, :max_neighbours]
            self.neigh_past = torch.from_numpy(neigh.astype(np.float16))
            future = z["future"]
            speed0 = z["current_speed"].astype(np.float32)
            self.speed0 = torch.from_numpy(speed0)
            self.target = torch.from_numpy(future_states(future[..., :2], future[..., 2], speed0, self.dt).astype(np.float32))
            self.world_from_agent = torch.from_numpy(z["world_from_agent"].astype(np.float64))
            self.raster_index = torch.from_numpy(z["raster_index"].astype(np.int64))
            rasters = z["rasters"]
            self.rasters = torch.from_numpy(rasters) if rasters.shape[0] else None
            self.raster_meta = torch.from_numpy(z["raster_meta"].astype(np.float64))
        self.pooled = None
        if map_resolution is not None and self.rasters is not None:
            self.pooled = self._pooled_crops(path, map_resolution, crop_dir)

    def _pooled_crops(self, path: Path, res: int, crop_dir: Optional[Path]) -> torch.Tensor:
        stamp = f"{path.stem}_{len(self)}_{int(path.stat().st_mtime)}_{res}.npy"
        file = crop_dir / stamp if crop_dir is not None else None
        if file is not None and file.is_file():
            return torch.from_numpy(np.load(file, allow_pickle=False))
        out = torch.full((len(self), 2, res, res), NO_MAP_FILL, dtype=torch.float16)
        has = (self.raster_index >= 0).nonzero()[:, 0]
        for start in range(0, len(has), 128):
            sel = has[start:start + 128]
            w = self.world_from_agent[sel]
            crop = maps.crop_batch_torch(self.rasters, self.raster_meta, self.raster_index[sel], w[:, :2], w[:, 2])
            out[sel] = torch.nn.functional.adaptive_avg_pool2d(crop, res).half()
        if file is not None:
            file.parent.mkdir(parents=True, exist_ok=True)
            np.save(file.with_suffix(".part.npy"), out.numpy())
            file.with_suffix(".part.npy").replace(file)
        return out

    def __len__(self):
        return len(self.speed0)


class SampleSet:
    """All samples of one or more caches; `batch(idx, generator, ...)` builds a training Batch."""

    def __init__(self, paths: Sequence[str | Path], max_neighbours: int = MODEL_NEIGHBOURS, map_resolution: Optional[int] = None,
                 crop_dir: Optional[Path] = None):
        """map_resolution None: 224x224 crops on the fly; otherwise pooled crops of that size, precomputed."""
        self.map_resolution = map_resolution
        self.caches = [_Cache(Path(p), max_neighbours, map_resolution, crop_dir) for p in paths]
        self.max_neighbours = max(c.neigh_past.shape[1] for c in self.caches)
        sizes = [len(c) for c in self.caches]
        self.offsets = np.concatenate([[0], np.cumsum(sizes)])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.caches]

    def targets(self) -> torch.Tensor:
        return torch.cat([c.target for c in self.caches])

    def batch(self, idx: np.ndarray, generator: Optional[torch.Generator] = None,
              map_dropout: float = 0.0, neighbour_dropout: float = 0.0, mirror: float = 0.0) -> Batch:
        """`mirror`: chance of reflecting a sample across its heading axis (agent y -> -y)."""
        idx = np.sort(np.asarray(idx))
        parts = []
        for k, c in enumerate(self.caches):
            sel = idx[(idx >= self.offsets[k]) & (idx < self.offsets[k + 1])] - self.offsets[k]
            if len(sel):
                parts.append(self._from_cache(c, torch.from_numpy(sel)))
        b = Batch(*[_cat([getattr(p, f) for p in parts]) for f in Batch.__dataclass_fields__])
        n = len(b.speed0)
        if map_dropout > 0:
            drop = torch.rand(n, generator=generator) < map_dropout
            b.raster[drop] = NO_MAP_FILL
        if neighbour_dropout > 0:
            drop = torch.rand(n, generator=generator) < neighbour_dropout
            b.neigh_past[drop] = 0.0  # availability 0 (and the zeroed features it implies)
        if mirror > 0:
            _mirror(b, torch.rand(n, generator=generator) < mirror)
        return b

    def _from_cache(self, c: _Cache, sel: torch.Tensor) -> Batch:
        neigh = c.neigh_past[sel].float()
        pad = self.max_neighbours - neigh.shape[1]
        if pad:
            neigh = torch.cat([neigh, neigh.new_zeros(len(sel), pad, *neigh.shape[2:])], 1)
        res = self.map_resolution or maps.CROP_SIZE
        if c.pooled is not None:
            return Batch(c.ego_past[sel], neigh, c.pooled[sel].float(), c.speed0[sel], c.target[sel])
        raster = torch.full((len(sel), 2, res, res), NO_MAP_FILL)
        ri = c.raster_index[sel]
        has = ri >= 0
        if c.rasters is not None and self.map_resolution is None and bool(has.any()):
            w = c.world_from_agent[sel][has]
            raster[has] = maps.crop_batch_torch(c.rasters, c.raster_meta, ri[has], w[:, :2], w[:, 2])
        return Batch(c.ego_past[sel], neigh, raster, c.speed0[sel], c.target[sel])


def _mirror(b: Batch, rows: torch.Tensor) -> None:
    """Reflect the chosen samples in place. The unicycle rollout is symmetric under (y, psi, omega) ->
    -(y, psi, omega), so a mirrored walk is as feasible and as likely as the original. Crop rows are
    flipped about the agent's row: exact up to one 224-grid pixel (8 cm at 12 px/m), as row r sits at
    y = (r - 112) / 12 and the flip maps it to 223 - r rather than 224 - r."""
    sign = 1.0 - 2.0 * rows.float()  # -1 for the mirrored samples
    for k in _HISTORY_ODD:
        b.ego_past[..., k] *= sign[:, None]
        b.neigh_past[..., k] *= sign[:, None, None]
    for k in _STATE_ODD:
        b.target[..., k] *= sign[:, None]
    b.raster[rows] = b.raster[rows].flip(-2)


def _cat(tensors: list[torch.Tensor]) -> torch.Tensor:
    return tensors[0] if len(tensors) == 1 else torch.cat(tensors)
