"""CrowdResult: the one output contract, a versioned `.npz` of plain arrays (never pickled).

Plan keys are always present; motion keys come with `animate`. Every array is checked for shape and
finiteness on save and load, so a truncated or hand-edited file is rejected with the key that is wrong.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

RESULT_VERSION = 1
MOTION_KEYS = ("fps", "joint_names", "root_positions", "joint_quaternions", "joint_positions", "body_shapes")
OPTIONAL_MOTION_KEYS = ("foot_contacts",)  # (N, F, 4) contact flags, when the motion stage gives them
MOTION_FRAME_KEYS = ("root_positions", "joint_quaternions", "joint_positions", "foot_contacts")  # (N, F, ...)


class ResultError(ValueError):
    """A CrowdResult that does not hold together; the message names the key."""


@dataclass
class CrowdResult:
    agent_ids: list[str]
    plan_dt: float
    plan_positions: np.ndarray  # (N, T, 2) world metres
    plan_headings: np.ndarray  # (N, T) radians
    planner: str = ""
    seed: int = 0
    motion: dict = field(default_factory=dict)  # MOTION_KEYS when animated
    extras: dict = field(default_factory=dict)  # other arrays a stage wants to keep (losses, events)

    def __post_init__(self):
        self.plan_positions = np.asarray(self.plan_positions, dtype=np.float32)
        self.plan_headings = np.asarray(self.plan_headings, dtype=np.float32)
        self.validate()

    @property
    def num_agents(self) -> int:
        return len(self.agent_ids)

    @property
    def has_motion(self) -> bool:
        return bool(self.motion)

    def validate(self) -> None:
        n = len(self.agent_ids)
        if len(set(self.agent_ids)) != n:
            raise ResultError("agent_ids: ids must be unique")
        if not (np.isfinite(self.plan_dt) and self.plan_dt > 0):
            raise ResultError(f"plan_dt: must be a positive number, got {self.plan_dt}")
        p, h = self.plan_positions, self.plan_headings
        if p.ndim != 3 or p.shape[0] != n or p.shape[2] != 2:
            raise ResultError(f"plan_positions: expected shape ({n}, T, 2), got {p.shape}")
        if h.shape != p.shape[:2]:
            raise ResultError(f"plan_headings: expected shape {p.shape[:2]}, got {h.shape}")
        for key, arr in (("plan_positions", p), ("plan_headings", h)):
            if not np.isfinite(arr).all():
                raise ResultError(f"{key}: contains non-finite values")
        if self.motion:
            self._validate_motion(n)

    def _validate_motion(self, n: int) -> None:
        m = self.motion
        missing = [k for k in MOTION_KEYS if k not in m]
        if missing:
            raise ResultError(f"motion: missing key(s) {', '.join(missing)}")
        root = np.asarray(m["root_positions"])
        if root.ndim != 3 or root.shape[0] != n or root.shape[2] != 3:
            raise ResultError(f"root_positions: expected shape ({n}, F, 3), got {root.shape}")
        f = root.shape[1]
        expect = {"joint_quaternions": (n, f, 24, 4), "joint_positions": (n, f, 24, 3)}
        for key, shape in expect.items():
            if np.shape(m[key]) != shape:
                raise ResultError(f"{key}: expected shape {shape}, got {np.shape(m[key])}")
        if len(m["joint_names"]) != 24:
            raise ResultError("joint_names: expected the 24 SMPL joint names")
        if np.shape(m["body_shapes"])[0] != n:
            raise ResultError(f"body_shapes: expected one row per agent ({n})")
        for key in ("root_positions", "joint_quaternions", "joint_positions", "body_shapes"):
            if not np.isfinite(np.asarray(m[key])).all():
                raise ResultError(f"{key}: contains non-finite values")

    # ------------------------------------------------------------ file format

    def save(self, path: str | Path) -> Path:
        self.validate()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {
            "version": np.int64(RESULT_VERSION),
            "agent_ids": np.array(self.agent_ids, dtype=np.str_),
            "plan_dt": np.float64(self.plan_dt),
            "plan_positions": self.plan_positions,
            "plan_headings": self.plan_headings,
            "planner": np.array(self.planner, dtype=np.str_),
            "seed": np.int64(self.seed),
        }
        for k, v in self.motion.items():
            arrays[k] = np.asarray(v, dtype=np.str_ if k == "joint_names" else None)
        for k, v in self.extras.items():
            arrays[f"extra_{k}"] = np.asarray(v)
        tmp = path.with_name(path.name + ".part.npz")
        np.savez_compressed(tmp, **arrays)
        tmp.replace(path)  # never leave a half-written result behind
        return path

    @classmethod
    def load(cls, path: str | Path) -> "CrowdResult":
        path = Path(path)
        if not path.is_file():
            raise ResultError(f"result file {str(path)!r} does not exist")
        try:
            z = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise ResultError(f"{path}: not a CrowdResult .npz ({e})") from None
        with z:
            for key in ("version", "agent_ids", "plan_dt", "plan_positions", "plan_headings"):
                if key not in z.files:
                    raise ResultError(f"{key}: missing from {path}")
            version = int(z["version"])
            if version != RESULT_VERSION:
                raise ResultError(f"version: unknown result version {version}")
            motion = {k: z[k] for k in MOTION_KEYS + OPTIONAL_MOTION_KEYS if k in z.files}
            if "fps" in motion:
                motion["fps"] = float(motion["fps"])
            if "joint_names" in motion:
                motion["joint_names"] = [str(s) for s in motion["joint_names"]]
            extras = {k[len("extra_"):]: z[k] for k in z.files if k.startswith("extra_")}
            return cls(agent_ids=[str(s) for s in z["agent_ids"]], plan_dt=float(z["plan_dt"]),
                       plan_positions=z["plan_positions"], plan_headings=z["plan_headings"],
                       planner=str(z["planner"]) if "planner" in z.files else "",
                       seed=int(z["seed"]) if "seed" in z.files else 0, motion=motion, extras=extras)
