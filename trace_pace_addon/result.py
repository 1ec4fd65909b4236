"""CrowdResult: the one output contract, a versioned `.npz` of plain arrays (never pickled).

Paths, all at the plan rate (`plan_dt`, 10 Hz), frame 0 at t = 0, T = duration / plan_dt + 1 frames:
  * `plan_positions` (N, T, 2), `plan_headings` (N, T): the EXECUTED root path of every agent, what its body
    did (the follower's path; for the open loop, where the follower executes the plan, the plan itself).
    Motion, bake curves and metrics read it. (The name is version 1's, kept so that every reader still works.)
  * `planned_positions`, `planned_headings` (same shapes, optional): what the planners asked for over the
    same instants: frame 0 the start, then for every replan the frames of its plan that the follower was
    given. Equal to the executed path for the open loop; they part where a body does not follow exactly.
  * `plans` (optional, `Plans`): every plan in full (e.g. TRACE's 5.2 s), as planned at each replan.
Per agent outcome (optional; None = not recorded, e.g. a version-1 file):
  * `waypoints` (`Waypoints`): every waypoint of every agent with the time the executed path reached it
    (NaN = missed) and its closest approach;
  * `events` (`Events`): what followers reported (falls, lost paths, contacts), kinds as int codes into
    `Events.kinds` (saved too; EVENT_KINDS first, in that order).
For a Blender bake (optional, None = not prepared):
  * `bodies` (`Bodies`, the worker's --bodies): every agent's rest skeleton `bodies_rest_joints` (N, 24, 3)
    and, with it or not at all, its skinned body mesh: `bodies_vertices` (N, V, 3) and the shared topology
    `bodies_faces` (F, 3), `bodies_joint_indices` (V, k), `bodies_joint_weights` (V, k); what Blender's
    Python cannot compute without the engine.
Plan keys are always present; motion keys come with `animate`; `extras` keeps any other arrays a stage
wants (per-plan losses, `physics_*`).
Every array is checked for shape and finiteness (and indices for range) on save and load, so a truncated or
hand-edited file is rejected with the key that is wrong. Version 3 added `bodies`: versions 1 and 2 kept
them as extras (`extra_bake_rest_joints`, `extra_bake_body_vertices`, ...), which load into `bodies`.
Version-1 files load (without the other optional parts).
"""
from __future__ import annotations

import glob
import os
import tempfile
import time
import unicodedata
import zipfile
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

RESULT_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)
MOTION_KEYS = ("fps", "joint_names", "root_positions", "joint_quaternions", "joint_positions", "body_shapes")
OPTIONAL_MOTION_KEYS = ("foot_contacts",)  # (N, F, 4) contact flags, when the motion stage gives them
MOTION_FRAME_KEYS = ("root_positions", "joint_quaternions", "joint_positions", "foot_contacts")  # (N, F, ...)
# Event kinds a follower reports (pace.follow.EVENT_KINDS): codes 0.. in this order; other kinds get later codes.
EVENT_KINDS = ("fell", "lost", "hit_obstacle", "hit_agent")
# Versions 1 and 2 kept the bodies as extras under these names (extra name -> Bodies field).
_V2_BODY_EXTRAS = {"bake_rest_joints": "rest_joints", "bake_body_vertices": "vertices", "bake_body_faces": "faces",
                   "bake_body_joint_indices": "joint_indices", "bake_body_joint_weights": "joint_weights"}


MAX_ID_LENGTH = 128  # = scene.MAX_ID_LENGTH: ids are stored fixed-width, so their length is bounded
MAX_SEED = 2**63 - 1  # stored as int64 (scenes give at most scene.MAX_SEED)
MAX_RESULT_BYTES = 16 * 2**30  # uncompressed arrays of one result file


class ResultError(ValueError):
    """A CrowdResult that does not hold together; the message names the key."""


class OutputError(ResultError):
    """An output file that cannot be written (a folder in the way, no permission, a full disk)."""


@contextmanager
def atomic_output(path: str | Path, what: str = "output") -> Iterator[Path]:
    """Write a file atomically: yields a fresh temporary path in the same folder (same suffix, unpredictable
    name), which is renamed over `path` only when the block succeeds. On any failure (an exception, a
    full disk, a cancel) the temporary file is removed and whatever was at `path` is left exactly as it
    was. A symlink at `path` is replaced, never written through. OS errors become an OutputError naming
    `what` and the path."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{what} {str(path)!r}: is a folder, not a file")
    folder = path.parent if str(path.parent) else Path(".")
    prefix, suffix = f".{path.name[:64]}.", ".part" + path.suffix
    try:
        folder.mkdir(parents=True, exist_ok=True)
        _remove_stale_parts(folder, prefix, suffix)
        fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=folder)
    except OSError as e:
        raise OutputError(f"{what} {str(path)!r}: cannot write in {str(folder)!r} "
                          f"({e.strerror or type(e).__name__})") from None
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        _unlink_quietly(tmp)
        raise OutputError(f"{what} {str(path)!r}: cannot write it ({e.strerror or type(e).__name__})") from None
    except BaseException:
        _unlink_quietly(tmp)
        raise


STALE_PART_SECONDS = 3600.0  # no write takes this long: an older temporary file is a killed writer's


def _remove_stale_parts(folder: Path, prefix: str, suffix: str) -> None:
    """Remove this output's temporary files left by a writer that was killed (kill -9 runs no cleanup)."""
    now = time.time()
    for leftover in folder.glob(glob.escape(prefix) + "*" + glob.escape(suffix)):
        try:
            if now - leftover.stat().st_mtime > STALE_PART_SECONDS:
                leftover.unlink()
        except OSError:
            pass  # gone already, or not ours to remove: the write goes on


def _write_npz(path: Path, arrays: dict) -> None:
    """np.savez_compressed's format, with the zip closed on failure too: numpy leaves it open when a write
    fails (a full disk), and its __del__ then prints a traceback at exit."""
    with open(path, "wb") as f, zipfile.ZipFile(f, "w", zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
        for key, value in arrays.items():
            with zf.open(f"{key}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)


def _unlink_quietly(path: Path) -> None:
    try:
        path.unlink()
    except OSError:
        pass


def check_agent_id(value, where: str = "agent_ids") -> str:
    """An id a result can store and give back unchanged: a non-empty string of at most MAX_ID_LENGTH
    characters, with no control characters (NUL included: fixed-width storage drops trailing NULs) and no
    lone surrogates (they cannot be written as UTF-8)."""
    if not isinstance(value, str) or not value:
        raise ResultError(f"{where}: expected a non-empty string, got {type(value).__name__}")
    if len(value) > MAX_ID_LENGTH:
        raise ResultError(f"{where}: an id of {len(value)} characters, longer than the supported {MAX_ID_LENGTH}")
    for ch in value:
        if unicodedata.category(ch) in ("Cc", "Cs"):
            raise ResultError(f"{where}: id {value[:40]!r} contains the character U+{ord(ch):04X} "
                              "(control characters and lone surrogates cannot be stored)")
    return value


def _array(value, dtype) -> np.ndarray:
    return np.asarray(value, dtype=dtype)


def _check_finite(key: str, arr: np.ndarray) -> None:
    if not np.isfinite(arr).all():
        raise ResultError(f"{key}: contains non-finite values")


@dataclass
class Waypoints:
    """Every agent's waypoints, flattened in agent then waypoint order (W rows), with what the run did.

    `reached_times`: when the executed path first came within crowd_state.REACHED of it (in order: a
    waypoint counts only after the one before it), NaN where it never did. `closest`: the executed path's
    closest distance to it from the frame the one before it was reached (t = 0 for the first) to the end.
    `target_times`: the scene's time for it, NaN for an untimed one.
    """
    agent: np.ndarray  # (W,) int agent index
    positions: np.ndarray  # (W, 2) world metres
    target_times: np.ndarray  # (W,) seconds, NaN = untimed
    reached_times: np.ndarray  # (W,) seconds, NaN = missed
    closest: np.ndarray  # (W,) metres

    KEYS = ("agent", "positions", "target_times", "reached_times", "closest")  # saved as waypoint_<key>

    def __post_init__(self):
        self.agent = _array(self.agent, np.int64).reshape(-1)
        self.positions = _array(self.positions, np.float64)
        if self.positions.size == 0:
            self.positions = self.positions.reshape(0, 2)
        for key in ("target_times", "reached_times", "closest"):
            setattr(self, key, _array(getattr(self, key), np.float64))

    def validate(self, n: int) -> None:
        w = len(self.agent)
        if np.any((self.agent < 0) | (self.agent >= n)):
            raise ResultError(f"waypoint_agent: agent indices must be in 0..{n - 1}")
        if np.any(np.diff(self.agent) < 0):
            raise ResultError("waypoint_agent: rows must be in agent order")
        if self.positions.shape != (w, 2):
            raise ResultError(f"waypoint_positions: expected shape ({w}, 2), got {self.positions.shape}")
        _check_finite("waypoint_positions", self.positions)
        for key in ("target_times", "reached_times", "closest"):
            arr = getattr(self, key)
            if arr.shape != (w,):
                raise ResultError(f"waypoint_{key}: expected shape ({w},), got {arr.shape}")
        _check_finite("waypoint_closest", self.closest)
        if np.any(self.closest < 0):
            raise ResultError("waypoint_closest: distances must be non-negative")
        if np.isinf(self.reached_times).any() or np.isinf(self.target_times).any():
            raise ResultError("waypoint_reached_times / waypoint_target_times: infinite (use NaN for none)")

    def of(self, agent: int) -> np.ndarray:
        """Row indices of one agent's waypoints, in order."""
        return np.flatnonzero(self.agent == agent)

    @property
    def reached(self) -> np.ndarray:
        return np.isfinite(self.reached_times)


@dataclass
class Events:
    """What followers reported, one row per event in report order: agent, kind code, time, position."""
    agent: np.ndarray  # (E,) int
    kind: np.ndarray  # (E,) int code into `kinds`
    time: np.ndarray  # (E,) seconds
    position: np.ndarray  # (E, 2) world metres
    kinds: tuple = EVENT_KINDS  # code -> name; EVENT_KINDS first

    KEYS = ("agent", "kind", "time", "position")  # saved as event_<key>, `kinds` as event_kind_names

    def __post_init__(self):
        self.agent = _array(self.agent, np.int64).reshape(-1)
        self.kind = _array(self.kind, np.int64).reshape(-1)
        self.time = _array(self.time, np.float64).reshape(-1)
        self.position = _array(self.position, np.float64)
        if self.position.size == 0:
            self.position = self.position.reshape(0, 2)
        self.kinds = tuple(str(k) for k in self.kinds)

    @classmethod
    def from_list(cls, events) -> "Events":
        """From objects with agent, kind (str), time and position ((x, y); a 3-D position keeps x, y),
        e.g. crowd_state.AgentEvent."""
        kinds = list(EVENT_KINDS)
        for e in events:
            if str(e.kind) not in kinds:
                kinds.append(str(e.kind))
        return cls(agent=[int(e.agent) for e in events], kind=[kinds.index(str(e.kind)) for e in events],
                   time=[float(e.time) for e in events],
                   position=np.array([tuple(e.position)[:2] for e in events], dtype=np.float64).reshape(-1, 2),
                   kinds=tuple(kinds))

    def validate(self, n: int) -> None:
        e = len(self.agent)
        for key in ("kind", "time"):
            if getattr(self, key).shape != (e,):
                raise ResultError(f"event_{key}: expected shape ({e},), got {getattr(self, key).shape}")
        if self.position.shape != (e, 2):
            raise ResultError(f"event_position: expected shape ({e}, 2), got {self.position.shape}")
        if np.any((self.agent < 0) | (self.agent >= n)):
            raise ResultError(f"event_agent: agent indices must be in 0..{n - 1}")
        if self.kinds[:len(EVENT_KINDS)] != EVENT_KINDS or len(set(self.kinds)) != len(self.kinds):
            raise ResultError(f"event_kind_names: must start with {', '.join(EVENT_KINDS)} and be unique")
        if np.any((self.kind < 0) | (self.kind >= len(self.kinds))):
            raise ResultError(f"event_kind: codes must be in 0..{len(self.kinds) - 1} (event_kind_names)")
        _check_finite("event_time", self.time)
        _check_finite("event_position", self.position)

    def __len__(self) -> int:
        return len(self.agent)

    def names(self) -> list[str]:
        """Each event's kind name."""
        return [self.kinds[int(k)] for k in self.kind]

    def of(self, agent: int, kind: Optional[str] = None) -> np.ndarray:
        """Row indices of one agent's events (of one kind), in report order."""
        mask = self.agent == agent
        if kind is not None:
            mask &= self.kind == (self.kinds.index(kind) if kind in self.kinds else -1)
        return np.flatnonzero(mask)


@dataclass
class Plans:
    """Every plan of a run in full: plan p was made at `start_times[p]`, its frame k is at start + (k + 1) dt.
    Plans shorter than the longest are padded with NaN after their `steps[p]` frames."""
    start_times: np.ndarray  # (P,) seconds
    steps: np.ndarray  # (P,) int frames of each plan
    positions: np.ndarray  # (P, N, H, 2)
    headings: np.ndarray  # (P, N, H)

    KEYS = ("start_times", "steps", "positions", "headings")  # saved as plans_<key>

    def __post_init__(self):
        self.start_times = _array(self.start_times, np.float64).reshape(-1)
        self.steps = _array(self.steps, np.int64).reshape(-1)
        self.positions = _array(self.positions, np.float32)
        self.headings = _array(self.headings, np.float32)

    @classmethod
    def stack(cls, start_times, positions: list, headings: list) -> "Plans":
        """From per-plan (N, T_p, 2) positions and (N, T_p) headings of varying T_p."""
        steps = [p.shape[1] for p in positions]
        h = max(steps, default=0)
        n = positions[0].shape[0] if positions else 0
        pos = np.full((len(steps), n, h, 2), np.nan, np.float32)
        head = np.full((len(steps), n, h), np.nan, np.float32)
        for k, (p, a) in enumerate(zip(positions, headings)):
            pos[k, :, :p.shape[1]] = p
            head[k, :, :a.shape[1]] = a
        return cls(start_times=start_times, steps=steps, positions=pos, headings=head)

    def validate(self, n: int) -> None:
        p = len(self.start_times)
        if self.steps.shape != (p,):
            raise ResultError(f"plans_steps: expected shape ({p},), got {self.steps.shape}")
        if self.positions.ndim != 4 or self.positions.shape[:2] != (p, n) or self.positions.shape[3] != 2:
            raise ResultError(f"plans_positions: expected shape ({p}, {n}, H, 2), got {self.positions.shape}")
        if self.headings.shape != self.positions.shape[:3]:
            raise ResultError(f"plans_headings: expected shape {self.positions.shape[:3]}, got {self.headings.shape}")
        h = self.positions.shape[2]
        if np.any((self.steps < 1) | (self.steps > h)):
            raise ResultError(f"plans_steps: each plan must have 1..{h} frames")
        _check_finite("plans_start_times", self.start_times)
        frames = np.arange(h)[None, :] < self.steps[:, None]  # (P, H) frames that exist
        for key, arr in (("plans_positions", self.positions), ("plans_headings", self.headings)):
            _check_finite(key, np.moveaxis(arr, 1, 2)[frames])  # the padding after `steps` may be NaN


@dataclass
class Bodies:
    """What a Blender bake needs that Blender's Python cannot compute (the worker's --bodies): every agent's
    rest skeleton and, optionally, its skinned body mesh. All agents share one mesh topology (V vertices,
    F triangles, k joint influences per vertex); only the vertex positions differ."""
    rest_joints: np.ndarray  # (N, 24, 3) world Z-up metres, the rest pose (motion.body.rest_joint_positions)
    vertices: Optional[np.ndarray] = None  # (N, V, 3) each agent's mesh in that rest pose
    faces: Optional[np.ndarray] = None  # (F, 3) int vertex indices
    joint_indices: Optional[np.ndarray] = None  # (V, k) int SMPL joint of each influence
    joint_weights: Optional[np.ndarray] = None  # (V, k)

    KEYS = ("rest_joints", "vertices", "faces", "joint_indices", "joint_weights")  # saved as bodies_<key>
    OPTIONAL = KEYS[1:]  # the mesh: all of these or none

    def __post_init__(self):
        self.rest_joints = _array(self.rest_joints, np.float32)
        for key in ("vertices", "joint_weights"):
            if getattr(self, key) is not None:
                setattr(self, key, _array(getattr(self, key), np.float32))
        for key in ("faces", "joint_indices"):  # integer dtype checked in validate: no silent rounding
            if getattr(self, key) is not None:
                setattr(self, key, np.asarray(getattr(self, key)))

    @property
    def has_mesh(self) -> bool:
        return self.vertices is not None

    def validate(self, n: int) -> None:
        if self.rest_joints.shape != (n, 24, 3):
            raise ResultError(f"bodies_rest_joints: expected shape ({n}, 24, 3), got {self.rest_joints.shape}")
        _check_finite("bodies_rest_joints", self.rest_joints)
        given = [k for k in self.OPTIONAL if getattr(self, k) is not None]
        if not given:
            return
        absent = [k for k in self.OPTIONAL if getattr(self, k) is None]
        if absent:
            raise ResultError(f"bodies_{absent[0]}: missing (bodies_{given[0]} is given; a body mesh needs "
                              f"{', '.join(self.OPTIONAL)})")
        v = self.vertices
        if v.ndim != 3 or v.shape[0] != n or v.shape[2] != 3:
            raise ResultError(f"bodies_vertices: expected shape ({n}, V, 3), got {v.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ResultError(f"bodies_faces: expected shape (F, 3), got {self.faces.shape}")
        ji = self.joint_indices
        if ji.ndim != 2 or ji.shape[0] != v.shape[1]:
            raise ResultError(f"bodies_joint_indices: expected shape ({v.shape[1]}, k), got {ji.shape}")
        if self.joint_weights.shape != ji.shape:
            raise ResultError(f"bodies_joint_weights: expected shape {ji.shape} (as bodies_joint_indices), "
                              f"got {self.joint_weights.shape}")
        _check_finite("bodies_vertices", v)
        _check_finite("bodies_joint_weights", self.joint_weights)
        for key, top in (("faces", v.shape[1]), ("joint_indices", 24)):
            arr = getattr(self, key)
            if arr.dtype.kind not in "iu":
                raise ResultError(f"bodies_{key}: expected integer indices, got {arr.dtype}")
            if arr.size and (arr.min() < 0 or arr.max() >= top):
                raise ResultError(f"bodies_{key}: indices must be in 0..{top - 1}")


_PARTS = (("waypoints", Waypoints, "waypoint_"), ("events", Events, "event_"), ("plans", Plans, "plans_"),
          ("bodies", Bodies, "bodies_"))


@dataclass
class CrowdResult:
    agent_ids: list[str]
    plan_dt: float
    plan_positions: np.ndarray  # (N, T, 2) world metres: the executed path (see the module docstring)
    plan_headings: np.ndarray  # (N, T) radians
    planner: str = ""
    seed: int = 0
    motion: dict = field(default_factory=dict)  # MOTION_KEYS when animated
    extras: dict = field(default_factory=dict)  # other arrays a stage wants to keep (losses, physics_*)
    planned_positions: Optional[np.ndarray] = None  # (N, T, 2) what the plans asked for; None = as executed
    planned_headings: Optional[np.ndarray] = None  # (N, T)
    waypoints: Optional[Waypoints] = None  # None = not recorded
    events: Optional[Events] = None  # None = not recorded
    plans: Optional[Plans] = None  # None = not recorded
    bodies: Optional[Bodies] = None  # None = not prepared for a bake (the worker's --bodies adds them)
    version: int = RESULT_VERSION  # the file version it was read from (RESULT_VERSION when made here)

    def __post_init__(self):
        self.plan_positions = np.asarray(self.plan_positions, dtype=np.float32)
        self.plan_headings = np.asarray(self.plan_headings, dtype=np.float32)
        if self.planned_positions is not None:
            self.planned_positions = np.asarray(self.planned_positions, dtype=np.float32)
        if self.planned_headings is not None:
            self.planned_headings = np.asarray(self.planned_headings, dtype=np.float32)
        self.validate()

    @property
    def num_agents(self) -> int:
        return len(self.agent_ids)

    @property
    def has_motion(self) -> bool:
        return bool(self.motion)

    @property
    def executed_positions(self) -> np.ndarray:
        """(N, T, 2) the executed root path (= plan_positions, version 1's name for it)."""
        return self.plan_positions

    @property
    def executed_headings(self) -> np.ndarray:
        return self.plan_headings

    def validate(self) -> None:
        n = len(self.agent_ids)
        for k, agent_id in enumerate(self.agent_ids):
            check_agent_id(agent_id, f"agent_ids[{k}]")
        if len(set(self.agent_ids)) != n:
            raise ResultError("agent_ids: ids must be unique")
        if isinstance(self.seed, (bool, np.bool_)) or not isinstance(self.seed, (int, np.integer)) \
                or not 0 <= int(self.seed) <= MAX_SEED:
            raise ResultError(f"seed: expected a whole number in 0..{MAX_SEED}")
        if not (np.isfinite(self.plan_dt) and self.plan_dt > 0):
            raise ResultError(f"plan_dt: must be a positive number, got {self.plan_dt}")
        p, h = self.plan_positions, self.plan_headings
        if p.ndim != 3 or p.shape[0] != n or p.shape[2] != 2:
            raise ResultError(f"plan_positions: expected shape ({n}, T, 2), got {p.shape}")
        if h.shape != p.shape[:2]:
            raise ResultError(f"plan_headings: expected shape {p.shape[:2]}, got {h.shape}")
        for key, arr in (("plan_positions", p), ("plan_headings", h)):
            _check_finite(key, arr)
        if (self.planned_positions is None) != (self.planned_headings is None):
            given, absent = (("planned_positions", "planned_headings") if self.planned_headings is None
                             else ("planned_headings", "planned_positions"))
            raise ResultError(f"{absent}: missing ({given} is given; give both or neither)")
        if self.planned_positions is not None:
            for key, arr, shape in (("planned_positions", self.planned_positions, p.shape),
                                    ("planned_headings", self.planned_headings, h.shape)):
                if arr.shape != shape:
                    raise ResultError(f"{key}: expected shape {shape} (as plan_positions), got {arr.shape}")
                _check_finite(key, arr)
        for name, kind, _ in _PARTS:
            part = getattr(self, name)
            if part is not None:
                if not isinstance(part, kind):
                    raise ResultError(f"{name}: expected a result.{kind.__name__}, got {type(part).__name__}")
                part.validate(n)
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

    def save(self, path: str | Path, atomic: bool = True) -> Path:
        """Validate and write the result. `atomic` (default): into a temporary file beside `path`, renamed
        over it when complete (see atomic_output); False writes `path` directly (a caller's staged file)."""
        self.validate()
        path = Path(path)
        arrays = {
            "version": np.int64(RESULT_VERSION),
            "agent_ids": np.array(self.agent_ids, dtype=np.str_),
            "plan_dt": np.float64(self.plan_dt),
            "plan_positions": self.plan_positions,
            "plan_headings": self.plan_headings,
            "planner": np.array(self.planner, dtype=np.str_),
            "seed": np.int64(self.seed),
        }
        if self.planned_positions is not None:
            arrays.update(planned_positions=self.planned_positions, planned_headings=self.planned_headings)
        for name, kind, prefix in _PARTS:
            part = getattr(self, name)
            if part is not None:
                arrays.update({prefix + k: getattr(part, k) for k in kind.KEYS if getattr(part, k) is not None})
        if self.events is not None:
            arrays["event_kind_names"] = np.array(self.events.kinds, dtype=np.str_)
        for k, v in self.motion.items():
            arrays[k] = np.asarray(v, dtype=np.str_ if k == "joint_names" else None)
        for k, v in self.extras.items():
            arrays[f"extra_{k}"] = np.asarray(v)
        if not atomic:
            _write_npz(path, arrays)
            return path
        with atomic_output(path, "result file") as tmp:  # never leave a half-written result behind
            _write_npz(tmp, arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "CrowdResult":
        """Read a result file. Every array's header is checked against the bytes the file really holds
        before anything is allocated; a truncated, corrupt or forged file is a ResultError naming it."""
        path = Path(path)
        if not path.is_file():
            raise ResultError(f"result file {str(path)!r} does not exist")
        _check_npz(path)
        try:
            return cls._load(path)
        except ResultError:
            raise
        except (OSError, ValueError, TypeError, KeyError, IndexError, EOFError, MemoryError, OverflowError) as e:
            raise ResultError(f"{path}: not a readable CrowdResult .npz ({type(e).__name__})") from None
        except Exception as e:  # zipfile.BadZipFile, zlib.error and the like from a corrupt archive
            raise ResultError(f"{path}: not a readable CrowdResult .npz ({type(e).__name__})") from None

    @classmethod
    def _load(cls, path: Path) -> "CrowdResult":
        try:
            z = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise ResultError(f"{path}: not a CrowdResult .npz ({type(e).__name__})") from None
        with z:
            for key in ("version", "agent_ids", "plan_dt", "plan_positions", "plan_headings"):
                if key not in z.files:
                    raise ResultError(f"{key}: missing from {path}")
            raw_version = z["version"]
            if raw_version.shape != () or raw_version.dtype.kind not in "iu":
                raise ResultError(f"version: not a version number in {path}")
            version = int(raw_version)
            if version not in READABLE_VERSIONS:
                raise ResultError(f"version: unknown result version {version} (this engine reads "
                                  f"{', '.join(map(str, READABLE_VERSIONS))})")
            motion = {k: z[k] for k in MOTION_KEYS + OPTIONAL_MOTION_KEYS if k in z.files}
            if "fps" in motion:
                motion["fps"] = float(motion["fps"])
            if "joint_names" in motion:
                motion["joint_names"] = [str(s) for s in motion["joint_names"]]
            extras = {k[len("extra_"):]: z[k] for k in z.files if k.startswith("extra_")}
            parts = {}
            for name, kind, prefix in _PARTS:
                optional = [prefix + k for k in getattr(kind, "OPTIONAL", ())]  # validate checks these
                keys = [prefix + k for k in kind.KEYS] + (["event_kind_names"] if kind is Events else [])
                present = [k for k in keys if k in z.files]
                if not present:
                    continue
                missing = [k for k in keys if k not in z.files and k not in optional]
                if missing:
                    raise ResultError(f"{missing[0]}: missing from {path} (it has {present[0]})")
                values = {k: z[prefix + k] for k in kind.KEYS if prefix + k in z.files}
                if kind is Events:
                    values["kinds"] = tuple(str(s) for s in z["event_kind_names"])
                parts[name] = kind(**values)
            if version < 3:
                parts.update(_v2_bodies(extras, len(z["agent_ids"]), path))
            planned = {k: z[k] for k in ("planned_positions", "planned_headings") if k in z.files}
            return cls(agent_ids=[str(s) for s in z["agent_ids"]], plan_dt=float(z["plan_dt"]),
                       plan_positions=z["plan_positions"], plan_headings=z["plan_headings"],
                       planner=str(z["planner"]) if "planner" in z.files else "",
                       seed=int(z["seed"]) if "seed" in z.files else 0, motion=motion, extras=extras,
                       version=version, **planned, **parts)


def _v2_bodies(extras: dict, n: int, path: Path) -> dict:
    """{"bodies": Bodies} from a version-1/2 file's `bake_*` extras (taken out of `extras`), {} without.
    Errors name the key the file has (extra_bake_...), not the version-3 one."""
    old = {name: extras.pop(key) for key, name in _V2_BODY_EXTRAS.items() if key in extras}
    if not old:
        return {}
    if "rest_joints" not in old:
        raise ResultError(f"extra_bake_rest_joints: missing from {path} (it has other extra_bake_* arrays)")
    bodies = Bodies(**old)
    try:
        bodies.validate(n)
    except ResultError as e:
        key, _, why = str(e).partition(":")
        legacy = {f"bodies_{name}": f"extra_{k}" for k, name in _V2_BODY_EXTRAS.items()}
        raise ResultError(f"{legacy.get(key, key)}:{why} (in {path})") from None
    return {"bodies": bodies}


def _check_npz(path: Path, what: str = "CrowdResult") -> None:
    """Bound a result file before reading it: a zip of .npy members whose headers claim no more data than
    each member holds, MAX_RESULT_BYTES in all (no decompression or header bombs)."""
    import zipfile

    from numpy.lib import format as npy

    try:
        with zipfile.ZipFile(path) as zf:
            members = zf.infolist()
            if sum(m.file_size for m in members) > MAX_RESULT_BYTES:
                raise ResultError(f"{path}: its arrays would take more than {MAX_RESULT_BYTES} bytes")
            for m in members:
                with zf.open(m) as f:
                    version = npy.read_magic(f)
                    read = npy.read_array_header_1_0 if version == (1, 0) else npy.read_array_header_2_0
                    shape, _, dtype = read(f, max_header_size=10_000)
                    claimed = int(np.prod(shape, dtype=object)) * dtype.itemsize
                    if dtype.hasobject or claimed > m.file_size:
                        raise ResultError(f"{m.filename.removesuffix('.npy')}: the array header in {path} "
                                          "does not match its data (corrupt or forged file)")
    except ResultError:
        raise
    except Exception as e:  # BadZipFile, zlib.error, ValueError of a bad header, OSError, ...
        raise ResultError(f"{path}: not a readable {what} .npz ({type(e).__name__})") from None
