"""CrowdScene: the one input contract between Blender (or a user's JSON) and the engine.

Plain data, versioned, JSON-serialisable. `CrowdScene.from_dict` validates everything before building
anything, so a bad file never half-loads; every error names the field (and agent id) and the reason.
"""
from __future__ import annotations

import json
import math
import os
import unicodedata
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np

SCENE_VERSION = 1
GENDERS = ("neutral", "female", "male")
PAST_DT = 0.1  # `past` is sampled at the planner's 10 Hz

# ---------------------------------------------------------------- supported ranges (one place)
# Validation enforces every one of these with a message that names the limit; inside them every stage's
# cost is linear or n log n in the counts.
MIN_DURATION = PAST_DT  # seconds: at least one planning step
MAX_DURATION = 600.0  # seconds
FPS_RANGE = (1, 240)
MAX_SEED = 2**32 - 1  # seeds are 0..MAX_SEED (every RNG of every stage takes them)
MAX_AGENTS = 20_000
MAX_ID_LENGTH = 128  # characters of an agent id
MAX_WAYPOINTS = 1_000  # per agent
MAX_PAST = 6_000  # points of an agent's `past` (10 min at 10 Hz)
MAX_COORDINATE = 1e5  # metres: |x|, |y| of every position, waypoint, polygon vertex and terrain origin
MAX_SCENE_EXTENT = 400.0  # metres: width and height of the box around agents, pasts, waypoints and polygons
MAX_HEADING = 1_000.0  # radians: |heading|
MAX_POLYGON_VERTICES = 5_000  # vertices of all obstacles and walkable polygons together
MAX_TERRAIN_HEIGHT = 10_000.0  # metres: |height| of a terrain heightfield value
MAX_TERRAIN_POINTS = 16_000_000  # vertices of a terrain heightfield
MAX_SCENE_FILE_BYTES = 64 * 2**20  # a scene JSON file
MAX_TERRAIN_FILE_BYTES = 256 * 2**20  # a terrain mesh or heightfield file
MAX_PATH_LENGTH = 1_024  # characters of a file path in a scene (and 255 per path component)
MESH_SUFFIXES = (".obj", ".ply", ".stl", ".glb", ".gltf")
HEIGHTFIELD_SUFFIXES = (".npy",)


class SceneError(ValueError):
    """Bad scene input. The message starts with the offending field, e.g. `agents[2] (id 'bob').speed`."""


class _HugeNumber:
    """A JSON number literal too long to be a sane value (kept as text; every number check refuses it)."""
    MAX_DIGITS = 100

    def __init__(self, text: str):
        self.digits = len(text)

    def __repr__(self) -> str:
        return f"<a {self.digits}-character number>"


def _json_number(convert):
    def parse(text: str):
        if len(text) > _HugeNumber.MAX_DIGITS:
            return _HugeNumber(text)
        return convert(text)
    return parse


def _json_object(where: str):
    def build(pairs):
        out = {}
        for key, value in pairs:
            if key in out:
                raise SceneError(f"{where}: duplicate key {_short(key)} in one object (JSON keys must be unique)")
            out[key] = value
        return out
    return build


def _short(value: Any, limit: int = 60) -> str:
    """repr() of a value cut to `limit` characters (errors never echo long input)."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def parse_json_text(raw: bytes, where: str) -> Any:
    """Scene JSON from bytes: UTF-8 only, unique keys, bounded number literals and nesting."""
    if raw.startswith(b"\xef\xbb\xbf"):
        raw = raw[3:]
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise SceneError(f"{where}: not UTF-8 text (invalid byte at offset {e.start}); save the scene as UTF-8") from None
    try:
        return json.loads(text, parse_int=_json_number(int), parse_float=_json_number(float),
                          object_pairs_hook=_json_object(where))
    except json.JSONDecodeError as e:
        raise SceneError(f"{where}: not valid JSON ({e.msg} at line {e.lineno})") from None
    except RecursionError:
        raise SceneError(f"{where}: JSON nested too deeply") from None


def check_seed(value: Any, where: str = "seed") -> int:
    """A seed: a whole number in 0..MAX_SEED."""
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_SEED:
        raise SceneError(f"{where}: expected a whole number in 0..{MAX_SEED} (MAX_SEED), got {_short(value)}")
    return value


# ---------------------------------------------------------------- value checks


def _number(value: Any, where: str, lo: float = -math.inf, hi: float = math.inf,
            lo_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SceneError(f"{where}: expected a number, got {_short(value)}")
    try:
        v = float(value)
    except OverflowError:
        v = math.inf
    if not math.isfinite(v):
        raise SceneError(f"{where}: must be finite, got {_short(value)}")
    if v < lo or (lo_open and v == lo) or v > hi:
        bracket = "(" if lo_open else "["
        raise SceneError(f"{where}: {v} is out of range {bracket}{lo}, {hi}]")
    return v


def _point(value: Any, where: str) -> tuple[float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise SceneError(f"{where}: expected [x, y], got {_short(value)}")
    return (_number(value[0], f"{where}[0]", -MAX_COORDINATE, MAX_COORDINATE),
            _number(value[1], f"{where}[1]", -MAX_COORDINATE, MAX_COORDINATE))


def _points(value: Any, where: str, min_count: int = 1, max_count: Optional[int] = None,
            limit_name: str = "") -> list[tuple[float, float]]:
    if not isinstance(value, (list, tuple)) or len(value) < min_count:
        raise SceneError(f"{where}: expected a list of at least {min_count} [x, y] points")
    if max_count is not None and len(value) > max_count:
        raise SceneError(f"{where}: {len(value)} points, more than the supported {max_count} ({limit_name})")
    return [_point(p, f"{where}[{i}]") for i, p in enumerate(value)]


def _mapping(value: Any, where: str, allowed: set[str]) -> dict:
    if not isinstance(value, dict):
        raise SceneError(f"{where}: expected an object, got {type(value).__name__}")
    unknown = sorted(set(value) - allowed, key=str)
    if unknown:
        raise SceneError(f"{where}: unknown field(s) {', '.join(str(k)[:40] for k in unknown[:5])}")
    return value


def _bool(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        raise SceneError(f"{where}: expected true or false, got {_short(value)}")
    return value


def _polygon(value: Any, where: str):
    from shapely.geometry import Polygon
    from shapely.validation import explain_validity

    pts = _points(value, where, min_count=3, max_count=MAX_POLYGON_VERTICES, limit_name="MAX_POLYGON_VERTICES")
    if len(pts) > 3 and pts[0] == pts[-1]:
        pts = pts[:-1]  # closed rings are accepted; stored open
    if len(pts) < 3:
        raise SceneError(f"{where}: a polygon needs at least 3 distinct points")
    centred = np.asarray(pts) - np.mean(pts, axis=0)
    if len(set(pts)) < 3 or np.linalg.matrix_rank(centred, tol=1e-9) < 2:
        raise SceneError(f"{where}: degenerate polygon (all points on one line)")
    poly = Polygon(pts)
    if not poly.is_valid:
        raise SceneError(f"{where}: invalid polygon ({explain_validity(poly)})")
    if poly.area < 1e-6:
        raise SceneError(f"{where}: degenerate polygon (zero area)")
    return pts, poly


# ---------------------------------------------------------------- the data


@dataclass
class Waypoint:
    position: tuple[float, float]
    time: Optional[float] = None  # seconds from scene start; None = reach it at any time


@dataclass
class Body:
    height: float = 1.75
    gender: str = "neutral"
    radius: float = 0.3  # collision disk used by planners and metrics


@dataclass
class Agent:
    id: str
    position: tuple[float, float]
    heading: float = 0.0  # radians, 0 = +X, counter-clockwise
    speed: float = 1.2  # preferred walking speed, m/s
    past: Optional[list[tuple[float, float]]] = None  # 10 Hz, oldest first, ends at position
    waypoints: list[Waypoint] = field(default_factory=list)
    body: Body = field(default_factory=Body)


@dataclass
class Obstacle:
    polygon: list[tuple[float, float]]
    height: float = 2.0


@dataclass
class Guidance:
    waypoints: bool = True
    obstacle_avoidance: bool = True
    agent_avoidance: bool = True
    social_groups: bool = True
    social_distance: float = 0.2  # extra gap between collision disks, metres
    target_speed: Optional[float] = None
    speed_limit: Optional[float] = None
    weights: dict[str, float] = field(default_factory=dict)  # per-objective overrides of the defaults


GUIDANCE_WEIGHT_NAMES = ("waypoint", "global_waypoint", "agent_avoidance", "social_groups",
                         "obstacle_avoidance", "target_speed", "speed_limit", "min_speed", "value")


@dataclass
class Terrain:
    """Either a mesh file (OBJ/PLY/STL/GLB, read with trimesh) or a heightfield.

    A heightfield is `heights` (rows along +Y, columns along +X) starting at `origin` with square
    `cell` size, given inline or as a `.npy` file (loaded without pickle).
    """
    mesh: Optional[str] = None
    heightfield: Optional[str] = None
    heights: Optional[list[list[float]]] = None
    origin: tuple[float, float] = (0.0, 0.0)
    cell: float = 0.1


@dataclass
class CrowdScene:
    agents: list[Agent]
    duration: float = 10.0
    fps: int = 30
    seed: int = 0
    groups: list[list[str]] = field(default_factory=list)
    obstacles: list[Obstacle] = field(default_factory=list)
    walkable: list[list[tuple[float, float]]] = field(default_factory=list)  # empty = walkable everywhere
    terrain: Optional[Terrain] = None
    guidance: Guidance = field(default_factory=Guidance)
    version: int = SCENE_VERSION

    # ------------------------------------------------------------ conversions

    def to_dict(self) -> dict:
        d = asdict(self)
        if self.terrain is None:
            d["terrain"] = None
        return _jsonable(d)

    def to_json(self, path: str | Path) -> None:
        from .result import atomic_output
        with atomic_output(path, "scene file") as tmp:
            Path(tmp).write_text(json.dumps(self.to_dict(), indent=2), encoding="utf-8")

    @classmethod
    def from_json(cls, path: str | Path, allow_outside_files: bool = False) -> "CrowdScene":
        """Read and validate a scene file. Its files (terrain) are resolved relative to the file's folder
        and must stay inside it unless `allow_outside_files`."""
        path = Path(path)
        try:
            if not path.is_file():
                raise SceneError(f"scene file {str(path)!r} does not exist")
            size = path.stat().st_size
            if size > MAX_SCENE_FILE_BYTES:
                raise SceneError(f"{path}: {size} bytes, larger than the supported {MAX_SCENE_FILE_BYTES} "
                                 "(MAX_SCENE_FILE_BYTES)")
            with open(path, "rb") as f:
                raw = f.read(MAX_SCENE_FILE_BYTES + 1)
        except SceneError:
            raise
        except (OSError, ValueError) as e:
            raise SceneError(f"scene file {_short(str(path), 200)}: cannot read it ({_os_reason(e)})") from None
        data = parse_json_text(raw, str(path))
        return cls.from_dict(data, base_dir=path.parent, allow_outside_files=allow_outside_files)

    @classmethod
    def from_dict(cls, data: Any, base_dir: str | Path | None = None,
                  allow_outside_files: bool = False) -> "CrowdScene":
        """Validate `data` (a scene as parsed JSON). Relative file paths are resolved against `base_dir`
        (default: the current folder); files outside it are refused unless `allow_outside_files`."""
        try:
            return _parse_scene(data, Path(base_dir) if base_dir is not None else Path.cwd(), allow_outside_files)
        except RecursionError:
            raise SceneError("scene: nested too deeply") from None

    # ------------------------------------------------------------ helpers for engine stages

    @property
    def agent_ids(self) -> list[str]:
        return [a.id for a in self.agents]

    def positions(self) -> np.ndarray:
        return np.array([a.position for a in self.agents], dtype=np.float64).reshape(-1, 2)

    def headings(self) -> np.ndarray:
        return np.array([a.heading for a in self.agents], dtype=np.float64)

    def radii(self) -> np.ndarray:
        return np.array([a.body.radius for a in self.agents], dtype=np.float64)

    def group_index(self) -> np.ndarray:
        """Per agent, the index of its group, or -1."""
        index = {a.id: i for i, a in enumerate(self.agents)}
        out = np.full(len(self.agents), -1, dtype=np.int64)
        for g, members in enumerate(self.groups):
            for m in members:
                out[index[m]] = g
        return out


def _os_reason(e: BaseException) -> str:
    """Why a file operation failed, without echoing the path back (it may be huge or hostile)."""
    return getattr(e, "strerror", None) or type(e).__name__


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


# ---------------------------------------------------------------- parsing + validation

_SCENE_FIELDS = {"version", "duration", "fps", "seed", "agents", "groups", "obstacles", "walkable",
                 "terrain", "guidance"}
_AGENT_FIELDS = {"id", "position", "heading", "speed", "past", "waypoints", "body"}


def _parse_scene(data: Any, base_dir: Path, allow_outside_files: bool = False) -> CrowdScene:
    data = _mapping(data, "scene", _SCENE_FIELDS)
    if "version" not in data:
        raise SceneError("version: missing (this engine reads version 1)")
    if type(data["version"]) is not int or data["version"] != SCENE_VERSION:
        raise SceneError(f"version: unknown version {_short(data['version'])} (this engine reads version {SCENE_VERSION})")
    duration = _number(data.get("duration", 10.0), "duration", 0.0, MAX_DURATION, lo_open=True)
    if duration < MIN_DURATION:
        raise SceneError(f"duration: {duration:g} s is shorter than the supported {MIN_DURATION:g} s "
                         "(MIN_DURATION, one planning step)")
    fps = data.get("fps", 30)
    if isinstance(fps, bool) or not isinstance(fps, int) or not FPS_RANGE[0] <= fps <= FPS_RANGE[1]:
        raise SceneError(f"fps: expected a whole number in [{FPS_RANGE[0]}, {FPS_RANGE[1]}], got {_short(fps)}")
    seed = check_seed(data.get("seed", 0), "seed")

    obstacles, obstacle_shapes = [], []
    raw_obstacles = data.get("obstacles", [])
    if not isinstance(raw_obstacles, list):
        raise SceneError("obstacles: expected a list")
    raw_walkable = data.get("walkable", [])
    if not isinstance(raw_walkable, list):
        raise SceneError("walkable: expected a list of polygons")
    vertices = 0
    for i, o in enumerate(raw_obstacles):
        where = f"obstacles[{i}]"
        o = _mapping(o, where, {"polygon", "height"})
        if "polygon" not in o:
            raise SceneError(f"{where}.polygon: missing")
        vertices = _count_vertices(vertices, o["polygon"], f"{where}.polygon")
        pts, poly = _polygon(o["polygon"], f"{where}.polygon")
        height = _number(o.get("height", 2.0), f"{where}.height", 0.0, 1000.0, lo_open=True)
        obstacles.append(Obstacle(pts, height))
        obstacle_shapes.append(poly)

    walkable, walkable_shapes = [], []
    for i, w in enumerate(raw_walkable):
        vertices = _count_vertices(vertices, w, f"walkable[{i}]")
        pts, poly = _polygon(w, f"walkable[{i}]")
        walkable.append(pts)
        walkable_shapes.append(poly)

    raw_agents = data.get("agents")
    if not isinstance(raw_agents, list) or not raw_agents:
        raise SceneError("agents: the scene needs at least one agent")
    if len(raw_agents) > MAX_AGENTS:
        raise SceneError(f"agents: {len(raw_agents)} agents, more than the supported {MAX_AGENTS} (MAX_AGENTS)")
    agents = [_parse_agent(a, i, duration) for i, a in enumerate(raw_agents)]
    _check_agents(agents, obstacle_shapes, walkable_shapes)
    _check_extent(agents, obstacles, walkable)

    groups = _parse_groups(data.get("groups", []), {a.id for a in agents})
    terrain = _parse_terrain(data.get("terrain"), base_dir, allow_outside_files)
    guidance = _parse_guidance(data.get("guidance", {}))
    return CrowdScene(agents=agents, duration=duration, fps=fps, seed=seed, groups=groups,
                      obstacles=obstacles, walkable=walkable, terrain=terrain, guidance=guidance)


def _count_vertices(total: int, polygon: Any, where: str) -> int:
    total += len(polygon) if isinstance(polygon, (list, tuple)) else 0
    if total > MAX_POLYGON_VERTICES:
        raise SceneError(f"{where}: the obstacles and walkable polygons have more than the supported "
                         f"{MAX_POLYGON_VERTICES} vertices together (MAX_POLYGON_VERTICES)")
    return total


def _check_extent(agents: list["Agent"], obstacles: list["Obstacle"], walkable: list) -> None:
    """The box around everything placed in the scene fits MAX_SCENE_EXTENT (the planners' map rasters)."""
    lo = np.full(2, np.inf)
    hi = np.full(2, -np.inf)

    def grow(points, where):
        nonlocal lo, hi
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if not len(pts):
            return
        lo, hi = np.minimum(lo, pts.min(axis=0)), np.maximum(hi, pts.max(axis=0))
        size = hi - lo
        if (size > MAX_SCENE_EXTENT).any():
            raise SceneError(f"{where}: the scene would span {size[0]:.0f} x {size[1]:.0f} m, more than the "
                             f"supported {MAX_SCENE_EXTENT:g} m (MAX_SCENE_EXTENT) across")

    grow([a.position for a in agents], "agents")
    for i, a in enumerate(agents):
        where = f"agents[{i}] (id {_short(a.id)})"
        if a.past:
            grow(a.past, f"{where}.past")
        if a.waypoints:
            grow([w.position for w in a.waypoints], f"{where}.waypoints")
    for i, o in enumerate(obstacles):
        grow(o.polygon, f"obstacles[{i}].polygon")
    for i, w in enumerate(walkable):
        grow(w, f"walkable[{i}]")


def _check_id(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise SceneError(f"{where}.id: expected a non-empty string, got {_short(value)}")
    if len(value) > MAX_ID_LENGTH:
        raise SceneError(f"{where}.id: {len(value)} characters, longer than the supported {MAX_ID_LENGTH} "
                         "(MAX_ID_LENGTH)")
    for ch in value:
        category = unicodedata.category(ch)
        if category == "Cs":
            raise SceneError(f"{where}.id: contains a lone surrogate (U+{ord(ch):04X}), not a character")
        if category == "Cc":
            raise SceneError(f"{where}.id: contains the control character U+{ord(ch):04X}")
    return value


def _parse_agent(a: Any, i: int, duration: float) -> Agent:
    where = f"agents[{i}]"
    a = _mapping(a, where, _AGENT_FIELDS)
    _check_id(a.get("id"), where)
    where = f"agents[{i}] (id {a['id']!r})"
    if "position" not in a:
        raise SceneError(f"{where}.position: missing")
    position = _point(a["position"], f"{where}.position")
    heading = _number(a.get("heading", 0.0), f"{where}.heading", -MAX_HEADING, MAX_HEADING)
    speed = _number(a.get("speed", 1.2), f"{where}.speed", 0.0, 5.0)

    past = None
    if a.get("past") is not None:
        past = _points(a["past"], f"{where}.past", max_count=MAX_PAST, limit_name="MAX_PAST")
        if math.dist(past[-1], position) > 1e-3:
            raise SceneError(f"{where}.past: must end at the agent's position {list(position)}, ends at {list(past[-1])}")

    waypoints = []
    raw_wps = a.get("waypoints", [])
    if not isinstance(raw_wps, list):
        raise SceneError(f"{where}.waypoints: expected a list")
    if len(raw_wps) > MAX_WAYPOINTS:
        raise SceneError(f"{where}.waypoints: {len(raw_wps)} waypoints, more than the supported {MAX_WAYPOINTS} "
                         "(MAX_WAYPOINTS)")
    for k, w in enumerate(raw_wps):
        ww = f"{where}.waypoints[{k}]"
        w = _mapping(w, ww, {"position", "time"})
        if "position" not in w:
            raise SceneError(f"{ww}.position: missing")
        t = w.get("time")
        if t is not None:
            t = _number(t, f"{ww}.time", 0.0, duration, lo_open=True)
        waypoints.append(Waypoint(_point(w["position"], f"{ww}.position"), t))
    timed = [w.time for w in waypoints if w.time is not None]
    if any(b <= a_ for a_, b in zip(timed, timed[1:])):
        raise SceneError(f"{where}.waypoints: arrival times must increase along the list")

    b = _mapping(a.get("body", {}), f"{where}.body", {"height", "gender", "radius"})
    gender = b.get("gender", "neutral")
    if not isinstance(gender, str) or gender not in GENDERS:
        raise SceneError(f"{where}.body.gender: expected one of {', '.join(GENDERS)}, got {_short(gender)}")
    body = Body(height=_number(b.get("height", 1.75), f"{where}.body.height", 0.5, 2.5),
                gender=gender,
                radius=_number(b.get("radius", 0.3), f"{where}.body.radius", 0.05, 1.5))
    return Agent(id=a["id"], position=position, heading=heading, speed=speed, past=past,
                 waypoints=waypoints, body=body)


def _check_agents(agents: list[Agent], obstacles, walkable) -> None:
    """Unique ids; every body disk clear of the obstacles, centres and waypoints on the walkable area;
    no two body disks overlapping. Linear memory and n log n time in the agents (a KD-tree, no N x N)."""
    import shapely
    from shapely.ops import unary_union

    seen = {}
    for i, a in enumerate(agents):
        if a.id in seen:
            raise SceneError(f"agents[{i}].id: duplicate id {a.id!r} (also agents[{seen[a.id]}])")
        seen[a.id] = i
    blocked = unary_union(obstacles) if obstacles else None
    free = unary_union(walkable) if walkable else None
    pos = np.array([a.position for a in agents], dtype=np.float64).reshape(-1, 2)
    rad = np.array([a.body.radius for a in agents], dtype=np.float64)
    wp_agent = np.array([i for i, a in enumerate(agents) for _ in a.waypoints], dtype=np.int64)
    wp_index = np.array([k for a in agents for k in range(len(a.waypoints))], dtype=np.int64)
    wp_pos = np.array([w.position for a in agents for w in a.waypoints], dtype=np.float64).reshape(-1, 2)

    def where(i):
        return f"agents[{i}] (id {agents[i].id!r})"

    def which(point, near: float = 0.0) -> str:
        """The first obstacle containing `point` (or within `near` of it), by field: 'obstacles[2]'."""
        p = shapely.Point(*point)
        return next(f"obstacles[{k}]" for k, o in enumerate(obstacles) if o.distance(p) <= near + 1e-9)

    if blocked is not None:
        shapely.prepare(blocked)
        inside = shapely.contains_xy(blocked, pos[:, 0], pos[:, 1])
        if inside.any():
            i = int(np.argmax(inside))
            raise SceneError(f"{where(i)}.position: inside an obstacle ({which(pos[i])})")
        gap = shapely.distance(blocked, shapely.points(pos))
        touching = gap < rad - 1e-9
        if touching.any():
            i = int(np.argmax(touching))
            raise SceneError(f"{where(i)}.position: its body (radius {rad[i]:.2f} m) overlaps an obstacle "
                             f"({which(pos[i], rad[i])}, {gap[i]:.2f} m from it)")
        if len(wp_pos):
            inside = shapely.contains_xy(blocked, wp_pos[:, 0], wp_pos[:, 1])
            if inside.any():
                k = int(np.argmax(inside))
                raise SceneError(f"{where(int(wp_agent[k]))}.waypoints[{int(wp_index[k])}].position: inside an "
                                 f"obstacle ({which(wp_pos[k])})")
    if free is not None:
        shapely.prepare(free)
        outside = ~shapely.intersects_xy(free, pos[:, 0], pos[:, 1])
        if outside.any():
            raise SceneError(f"{where(int(np.argmax(outside)))}.position: outside the walkable area")
        if len(wp_pos):
            outside = ~shapely.intersects_xy(free, wp_pos[:, 0], wp_pos[:, 1])
            if outside.any():
                k = int(np.argmax(outside))
                raise SceneError(f"{where(int(wp_agent[k]))}.waypoints[{int(wp_index[k])}].position: "
                                 "outside the walkable area")
    if len(agents) > 1:
        from scipy.spatial import cKDTree

        pairs = cKDTree(pos).query_pairs(r=2.0 * float(rad.max()), output_type="ndarray")
        if len(pairs):
            j, i = pairs.min(axis=1), pairs.max(axis=1)
            d = np.linalg.norm(pos[i] - pos[j], axis=1)
            overlap = d < (rad[i] + rad[j]) - 1e-9
            if overlap.any():
                order = np.lexsort((i[overlap], j[overlap]))[0]  # the first pair (j, i), j < i, as a scan meets it
                j, i, d = int(j[overlap][order]), int(i[overlap][order]), float(d[overlap][order])
                raise SceneError(f"{where(i)}.position: overlaps agent {agents[j].id!r} "
                                 f"({d:.2f} m apart, radii {rad[i]:.2f} + {rad[j]:.2f})")


def _parse_groups(raw: Any, ids: set[str]) -> list[list[str]]:
    if not isinstance(raw, list):
        raise SceneError("groups: expected a list of lists of agent ids")
    groups, owner = [], {}
    for g, members in enumerate(raw):
        where = f"groups[{g}]"
        if not isinstance(members, list) or not all(isinstance(m, str) for m in members):
            raise SceneError(f"{where}: expected a list of agent ids")
        if len(members) > MAX_AGENTS:
            raise SceneError(f"{where}: more members than the supported {MAX_AGENTS} agents (MAX_AGENTS)")
        if len(set(members)) < 2:
            raise SceneError(f"{where}: a social group needs at least two different agents")
        for m in members:
            if m not in ids:
                raise SceneError(f"{where}: agent {_short(m)} does not exist")
            if m in owner and owner[m] != g:
                raise SceneError(f"{where}: agent {_short(m)} is already in groups[{owner[m]}]")
            owner[m] = g
        groups.append(list(dict.fromkeys(members)))
    return groups


def _parse_terrain(raw: Any, base_dir: Path, allow_outside_files: bool = False) -> Optional[Terrain]:
    if raw is None:
        return None
    raw = _mapping(raw, "terrain", {"mesh", "heightfield", "heights", "origin", "cell"})
    sources = [k for k in ("mesh", "heightfield", "heights") if raw.get(k) is not None]
    if len(sources) != 1:
        raise SceneError("terrain: give exactly one of mesh, heightfield (a .npy file) or heights")
    t = Terrain(origin=_point(raw.get("origin", [0.0, 0.0]), "terrain.origin"),
                cell=_number(raw.get("cell", 0.1), "terrain.cell", 0.0, 100.0, lo_open=True))
    for key, suffixes in (("mesh", MESH_SUFFIXES), ("heightfield", HEIGHTFIELD_SUFFIXES)):
        if raw.get(key) is not None:
            path = scene_file(raw[key], f"terrain.{key}", base_dir, allow_outside_files, suffixes)
            if key == "heightfield":
                from .terrain import TerrainFileError, check_npy

                try:
                    check_npy(path, MAX_TERRAIN_POINTS)
                except TerrainFileError as e:
                    raise SceneError(f"terrain.heightfield: {raw[key]!r}: {e}") from None
            elif path.suffix.lower() in (".gltf", ".glb"):
                from .terrain import TerrainFileError, gltf_uris

                try:
                    uris = gltf_uris(path)
                except TerrainFileError as e:
                    raise SceneError(f"terrain.mesh: {raw[key]!r}: {e}") from None
                for uri in uris:
                    scene_file(uri, f"terrain.mesh: {raw[key]!r}: buffer", path.parent, allow_outside_files,
                               None, root=base_dir)
            setattr(t, key, str(path))
    if raw.get("heights") is not None:
        t.heights = _heights(raw["heights"]).tolist()
    return t


def _heights(h: Any) -> np.ndarray:
    """Inline terrain heights: a rectangular list of rows of real numbers, bounded in count and size."""
    if not isinstance(h, (list, tuple)) or not h or not all(isinstance(r, (list, tuple)) for r in h):
        raise SceneError("terrain.heights: expected a rectangular list of rows of numbers")
    width = len(h[0])
    if width * len(h) > MAX_TERRAIN_POINTS:
        raise SceneError(f"terrain.heights: more than the supported {MAX_TERRAIN_POINTS} values (MAX_TERRAIN_POINTS)")
    for r, row in enumerate(h):
        if len(row) != width:
            raise SceneError(f"terrain.heights[{r}]: {len(row)} values, row 0 has {width} (rows must be equally long)")
        for c, v in enumerate(row):
            if type(v) not in (int, float):
                raise SceneError(f"terrain.heights[{r}][{c}]: expected a number, got {_short(v)}")
    try:
        arr = np.asarray(h, dtype=np.float64)
    except OverflowError:
        arr = np.full((1, 1), np.inf)
    if arr.ndim != 2 or min(arr.shape) < 2:
        raise SceneError("terrain.heights: expected at least 2 x 2 rows of numbers")
    if not np.isfinite(arr).all():
        raise SceneError("terrain.heights: must be finite")
    if np.abs(arr).max() > MAX_TERRAIN_HEIGHT:
        raise SceneError(f"terrain.heights: values must be within +-{MAX_TERRAIN_HEIGHT:g} m (MAX_TERRAIN_HEIGHT)")
    return arr


def scene_file(value: Any, where: str, base_dir: Path, allow_outside_files: bool = False,
               suffixes: Optional[tuple] = (), root: Optional[Path] = None) -> Path:
    """A file named by a scene: resolved relative to `base_dir` (symlinks followed), inside `root` (default
    `base_dir`) unless `allow_outside_files`, existing, of a known suffix and at most MAX_TERRAIN_FILE_BYTES.
    Errors name the field and what the scene said, never the file's contents."""
    if not isinstance(value, str) or not value:
        raise SceneError(f"{where}: expected a file path, got {_short(value)}")
    shown = _short(value, 80)
    if "\x00" in value:
        raise SceneError(f"{where}: file path {shown} contains a NUL character")
    if len(value) > MAX_PATH_LENGTH or any(len(part) > 255 for part in value.replace("\\", "/").split("/")):
        raise SceneError(f"{where}: file path {shown} is too long (at most {MAX_PATH_LENGTH} characters, "
                         "255 per folder or file name; MAX_PATH_LENGTH)")
    if any(unicodedata.category(ch) == "Cs" for ch in value):
        raise SceneError(f"{where}: file path {shown} contains a lone surrogate")
    if suffixes and Path(value).suffix.lower() not in suffixes:
        raise SceneError(f"{where}: file {shown} must end in {', '.join(suffixes)}")
    try:
        path = (Path(base_dir) / value).resolve()
        root = Path(root if root is not None else base_dir).resolve()
        if not allow_outside_files and not path.is_relative_to(root):
            raise SceneError(f"{where}: file {shown} is outside the scene's folder (files must be in the folder of "
                             "the scene or below it; allow others with --allow-outside-files)")
        if not path.is_file():
            raise SceneError(f"{where}: file {shown} does not exist")
        size = path.stat().st_size
    except SceneError:
        raise
    except (OSError, ValueError, RuntimeError) as e:
        raise SceneError(f"{where}: cannot use file {shown} ({_os_reason(e)})") from None
    if size > MAX_TERRAIN_FILE_BYTES:
        raise SceneError(f"{where}: file {shown} has {size} bytes, more than the supported "
                         f"{MAX_TERRAIN_FILE_BYTES} (MAX_TERRAIN_FILE_BYTES)")
    return path


def _parse_guidance(raw: Any) -> Guidance:
    raw = _mapping(raw, "guidance", {"waypoints", "obstacle_avoidance", "agent_avoidance", "social_groups",
                                     "social_distance", "target_speed", "speed_limit", "weights"})
    g = Guidance()
    for key in ("waypoints", "obstacle_avoidance", "agent_avoidance", "social_groups"):
        if key in raw:
            setattr(g, key, _bool(raw[key], f"guidance.{key}"))
    if "social_distance" in raw:
        g.social_distance = _number(raw["social_distance"], "guidance.social_distance", 0.0, 5.0)
    for key in ("target_speed", "speed_limit"):
        if raw.get(key) is not None:
            setattr(g, key, _number(raw[key], f"guidance.{key}", 0.0, 5.0))
    weights = raw.get("weights", {})
    weights = _mapping(weights, "guidance.weights", set(GUIDANCE_WEIGHT_NAMES))
    g.weights = {k: _number(v, f"guidance.weights.{k}", 0.0) for k, v in weights.items()}
    return g
