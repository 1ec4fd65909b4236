"""Terrain heightfields: ground height under any XY point, from a mesh, a .npy grid or inline heights.

`Heightfield(origin, cell, heights)`: `heights[row, col]` is the ground height (world Z, metres) at the
grid vertex (origin_x + col*cell, origin_y + row*cell): rows run along +Y, columns along +X, the same
layout as `scene.Terrain`. Between vertices heights are bilinear; outside the grid the nearest edge value
is used (clamped), so a heightfield never returns NaN.

Meshes are read in world coordinates, Z up, as stored (OBJ / PLY / STL); glTF (.glb/.gltf), whose
specification fixes +Y up, is turned to Z up the way Blender imports it ((x, y, z) -> (x, -z, y)).
`from_mesh` casts one vertical ray down through every grid vertex and keeps the highest surface hit.
trimesh.ray needs rtree or embree, which the pinned environment does not have, so the rays are cast
exactly by rasterising every triangle's XY projection onto the grid (vectorised z-buffer, max wins),
which gives the same first-hit heights. Vertices no ray hits get the mesh's lowest vertex Z.
"""
from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

_TRIANGLE_BATCH_POINTS = 2_000_000  # candidate (triangle, vertex) pairs tested per vectorised pass
MAX_GRID_POINTS = 16_000_000  # = scene.MAX_TERRAIN_POINTS: a mesh's height grid
MAX_GLTF_JSON_BYTES = 16 * 2**20


class TerrainFileError(ValueError):
    """A terrain file that cannot be used; the message says why without quoting the file's contents."""


def check_npy(path: str | Path, max_points: int) -> tuple[tuple, np.dtype]:
    """Shape and dtype of a `.npy` heightfield from its header alone, before any array is allocated:
    a 2-D real (integer or float) array of at most `max_points` values that the file really holds."""
    from numpy.lib import format as npy

    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            version = npy.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = npy.read_array_header_1_0(f, max_header_size=10_000)
            elif version in ((2, 0), (3, 0)):
                shape, fortran, dtype = npy.read_array_header_2_0(f, max_header_size=10_000)
            else:
                raise TerrainFileError(f"unknown .npy format version {version}")
            offset = f.tell()
    except TerrainFileError:
        raise
    except (OSError, ValueError, SyntaxError, EOFError, struct.error) as e:
        raise TerrainFileError(f"not a readable .npy file ({type(e).__name__})") from None
    if dtype.hasobject or dtype.kind not in "iuf":
        raise TerrainFileError(f"expected real numbers (integer or float), the file holds {dtype}")
    if len(shape) != 2 or min(shape) < 1:
        raise TerrainFileError(f"expected a 2-D array, the file holds shape {shape}")
    count = int(np.prod(shape, dtype=object))
    if count > max_points:
        raise TerrainFileError(f"{shape[0]} x {shape[1]} values, more than the supported {max_points}")
    if count * dtype.itemsize > size - offset:
        raise TerrainFileError(f"truncated: its header says {shape} {dtype}, the file is {size} bytes")
    return tuple(shape), dtype


def gltf_uris(path: str | Path) -> list[str]:
    """The external (non-`data:`) buffer and image URIs of a .gltf or .glb file, percent-decoded."""
    from urllib.parse import unquote

    path = Path(path)
    try:
        with open(path, "rb") as f:
            if path.suffix.lower() == ".glb":
                head = f.read(20)
                if len(head) < 20 or head[:4] != b"glTF":
                    raise TerrainFileError("not a binary glTF file")
                length, kind = struct.unpack("<II", head[12:20])
                if kind != 0x4E4F534A or length > MAX_GLTF_JSON_BYTES:
                    raise TerrainFileError("not a binary glTF file (bad JSON chunk)")
                text = f.read(length)
            else:
                text = f.read(MAX_GLTF_JSON_BYTES + 1)
                if len(text) > MAX_GLTF_JSON_BYTES:
                    raise TerrainFileError(f"glTF JSON larger than {MAX_GLTF_JSON_BYTES} bytes")
        doc = json.loads(text.decode("utf-8"))
    except TerrainFileError:
        raise
    except (OSError, ValueError, RecursionError, struct.error) as e:
        raise TerrainFileError(f"not a readable glTF file ({type(e).__name__})") from None
    if not isinstance(doc, dict):
        raise TerrainFileError("not a glTF file")
    uris = []
    for key in ("buffers", "images"):
        items = doc.get(key, [])
        for item in items if isinstance(items, list) else []:
            uri = item.get("uri") if isinstance(item, dict) else None
            if isinstance(uri, str) and not uri.startswith("data:"):
                uris.append(unquote(uri))
    return uris


class Heightfield:
    """Ground heights on a regular grid; see the module docstring for the layout."""

    def __init__(self, origin: Sequence[float], cell: float, heights: np.ndarray):
        heights = np.asarray(heights)
        if heights.dtype.kind not in "iuf":
            raise ValueError(f"heights: expected real numbers, got {heights.dtype}")
        heights = heights.astype(np.float64, copy=False)
        if heights.ndim != 2 or min(heights.shape) < 1:
            raise ValueError(f"heights: expected a 2-D grid, got shape {heights.shape}")
        if not np.isfinite(heights).all():
            raise ValueError("heights: must be finite")
        if not (np.isfinite(cell) and cell > 0):
            raise ValueError(f"cell: must be a positive number, got {cell}")
        self.origin = (float(origin[0]), float(origin[1]))
        self.cell = float(cell)
        self.heights = heights

    # ------------------------------------------------------------ construction

    @classmethod
    def flat(cls, height: float = 0.0) -> "Heightfield":
        """Level ground everywhere (one vertex, clamped to the whole plane)."""
        return cls((0.0, 0.0), 1.0, np.full((1, 1), float(height)))

    @classmethod
    def from_mesh(cls, mesh, cell: float = 0.1, bounds: Optional[Sequence[float]] = None) -> "Heightfield":
        """Heights of a trimesh.Trimesh (Z up) by vertical ray casting on a `cell` grid.

        `bounds` = (xmin, ymin, xmax, ymax) defaults to the mesh's XY extent; the grid starts at
        (xmin, ymin) and has enough vertices to reach xmax and ymax.
        """
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64)
        if len(faces) == 0:
            raise ValueError("mesh: has no faces")
        if bounds is None:
            lo, hi = vertices[:, :2].min(axis=0), vertices[:, :2].max(axis=0)
        else:
            lo, hi = np.array(bounds[:2], float), np.array(bounds[2:], float)
        cols = int(np.floor((hi[0] - lo[0]) / cell + 1e-9)) + 1
        rows = int(np.floor((hi[1] - lo[1]) / cell + 1e-9)) + 1
        if cols * rows > MAX_GRID_POINTS:
            raise TerrainFileError(f"its {cols} x {rows} height grid at {cell:g} m cells is more than the supported "
                                   f"{MAX_GRID_POINTS} points (MAX_TERRAIN_POINTS); give a larger terrain.cell")
        top = _highest_hits(vertices[faces], lo, cell, rows, cols)
        heights = np.where(np.isfinite(top), top, vertices[:, 2].min())
        return cls((lo[0], lo[1]), cell, heights)

    @classmethod
    def from_terrain(cls, terrain) -> "Heightfield":
        """From a `scene.Terrain`: a mesh file, a .npy heightfield (never unpickled) or inline heights."""
        from .scene import SceneError

        if terrain.mesh is not None:
            import trimesh

            try:
                # materials are never read: an OBJ's mtllib could name any file, and heights need none
                extra = {"skip_materials": True} if Path(terrain.mesh).suffix.lower() == ".obj" else {}
                mesh = trimesh.load(terrain.mesh, force="mesh", **extra)
            except Exception as e:  # trimesh raises many types for unreadable files; never quote their text
                raise SceneError(f"terrain.mesh: cannot read {terrain.mesh!r} as a mesh ({type(e).__name__})") from None
            if not hasattr(mesh, "faces") or not hasattr(mesh, "vertices"):
                raise SceneError(f"terrain.mesh: {terrain.mesh!r} holds no triangle mesh")
            if Path(terrain.mesh).suffix.lower() in (".glb", ".gltf"):
                v = np.asarray(mesh.vertices)
                mesh = trimesh.Trimesh(np.stack([v[:, 0], -v[:, 2], v[:, 1]], axis=1), mesh.faces, process=False)
            if len(mesh.faces) == 0:
                raise SceneError(f"terrain.mesh: {terrain.mesh!r} has no triangles")
            try:
                return cls.from_mesh(mesh, cell=terrain.cell)
            except TerrainFileError as e:  # a run-time limit, reported like validation's
                raise SceneError(f"terrain.mesh: {terrain.mesh!r}: {e}") from None
        if terrain.heightfield is not None:
            from .scene import MAX_TERRAIN_HEIGHT, MAX_TERRAIN_POINTS

            try:
                check_npy(terrain.heightfield, MAX_TERRAIN_POINTS)
                heights = np.load(terrain.heightfield, allow_pickle=False)
            except TerrainFileError as e:
                raise SceneError(f"terrain.heightfield: {terrain.heightfield!r}: {e}") from None
            except (ValueError, OSError, EOFError) as e:
                raise SceneError(f"terrain.heightfield: cannot read {terrain.heightfield!r} as .npy "
                                 f"({type(e).__name__})") from None
            if (heights.ndim != 2 or heights.dtype.kind not in "iuf" or not np.isfinite(heights).all()
                    or np.abs(heights).max() > MAX_TERRAIN_HEIGHT):
                raise SceneError(f"terrain.heightfield: expected a finite 2-D array of real heights within "
                                 f"+-{MAX_TERRAIN_HEIGHT:g} m (MAX_TERRAIN_HEIGHT), got {heights.dtype} {heights.shape}")
            return cls(terrain.origin, terrain.cell, heights)
        if terrain.heights is not None:
            return cls(terrain.origin, terrain.cell, np.asarray(terrain.heights, dtype=np.float64))
        raise SceneError("terrain: give exactly one of mesh, heightfield (a .npy file) or heights")

    # ------------------------------------------------------------ queries

    def _grid_coords(self, xy: np.ndarray):
        xy = np.asarray(xy, dtype=np.float64)
        rows, cols = self.heights.shape
        gx = np.clip((xy[..., 0] - self.origin[0]) / self.cell, 0.0, cols - 1)
        gy = np.clip((xy[..., 1] - self.origin[1]) / self.cell, 0.0, rows - 1)
        c0 = np.minimum(np.floor(gx).astype(np.int64), max(cols - 2, 0))
        r0 = np.minimum(np.floor(gy).astype(np.int64), max(rows - 2, 0))
        c1 = np.minimum(c0 + 1, cols - 1)
        r1 = np.minimum(r0 + 1, rows - 1)
        h = self.heights
        return gx - c0, gy - r0, h[r0, c0], h[r0, c1], h[r1, c0], h[r1, c1]

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) world XY -> (...) ground height, bilinear inside the grid, clamped outside."""
        fx, fy, h00, h01, h10, h11 = self._grid_coords(xy)
        return (h00 * (1 - fx) + h01 * fx) * (1 - fy) + (h10 * (1 - fx) + h11 * fx) * fy

    def normals_at(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) world XY -> (..., 3) unit up-facing normals of the bilinear surface (flat outside)."""
        xy = np.asarray(xy, dtype=np.float64)
        fx, fy, h00, h01, h10, h11 = self._grid_coords(xy)
        rows, cols = self.heights.shape
        gx = (xy[..., 0] - self.origin[0]) / self.cell
        gy = (xy[..., 1] - self.origin[1]) / self.cell
        inside_x = (gx >= 0) & (gx <= cols - 1)
        inside_y = (gy >= 0) & (gy <= rows - 1)
        dhdx = np.where(inside_x, ((h01 - h00) * (1 - fy) + (h11 - h10) * fy) / self.cell, 0.0)
        dhdy = np.where(inside_y, ((h10 - h00) * (1 - fx) + (h11 - h01) * fx) / self.cell, 0.0)
        n = np.stack([-dhdx, -dhdy, np.ones_like(dhdx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    # ------------------------------------------------------------ files

    def save(self, path: str | Path) -> None:
        """Write an .npz atomically (a temporary file beside `path`, renamed when complete)."""
        from .result import atomic_output
        with atomic_output(path, "heightfield file") as tmp, open(tmp, "wb") as f:
            np.savez(f, origin=np.array(self.origin), cell=np.array(self.cell), heights=self.heights)

    @classmethod
    def load(cls, path: str | Path) -> "Heightfield":
        from .result import _check_npz
        _check_npz(Path(path), "heightfield")  # headers against the data before anything is allocated
        with np.load(path, allow_pickle=False) as f:
            missing = {"origin", "cell", "heights"} - set(f.files)
            if missing:
                raise ValueError(f"{path}: not a heightfield file (missing {', '.join(sorted(missing))})")
            return cls(f["origin"], float(f["cell"]), f["heights"])


def bilinear(grid, gx, gy):
    """A (rows, cols) torch grid sampled bilinearly at fractional column / row indices gx, gy (tensors of
    one shape, clamped to the grid), differentiable in them: the terrain lookup of the task value and the
    obstacle depth of TRACE's guidance share it."""
    rows, cols = grid.shape
    gx, gy = gx.clamp(0, cols - 1), gy.clamp(0, rows - 1)
    c0 = gx.detach().floor().long().clamp(max=max(cols - 2, 0))
    r0 = gy.detach().floor().long().clamp(max=max(rows - 2, 0))
    c1, r1 = (c0 + 1).clamp(max=cols - 1), (r0 + 1).clamp(max=rows - 1)
    fx, fy = gx - c0, gy - r0
    return (grid[r0, c0] * (1 - fx) + grid[r0, c1] * fx) * (1 - fy) + (grid[r1, c0] * (1 - fx) + grid[r1, c1] * fx) * fy


def _highest_hits(triangles: np.ndarray, origin: np.ndarray, cell: float, rows: int, cols: int) -> np.ndarray:
    """Per grid vertex, the highest Z where a vertical line through it meets a triangle (NaN = none).

    triangles (F, 3, 3). Each triangle is tested only against the vertices inside its XY bounding box;
    the (triangle, vertex) pairs are expanded with np.repeat and processed in batches.
    """
    top = np.full(rows * cols, -np.inf)
    g = (triangles[:, :, :2] - origin) / cell  # grid coordinates of the corners
    c_lo = np.clip(np.ceil(g[:, :, 0].min(axis=1) - 1e-9), 0, cols).astype(np.int64)
    c_hi = np.clip(np.floor(g[:, :, 0].max(axis=1) + 1e-9), -1, cols - 1).astype(np.int64)
    r_lo = np.clip(np.ceil(g[:, :, 1].min(axis=1) - 1e-9), 0, rows).astype(np.int64)
    r_hi = np.clip(np.floor(g[:, :, 1].max(axis=1) + 1e-9), -1, rows - 1).astype(np.int64)
    nc = np.maximum(c_hi - c_lo + 1, 0)
    nr = np.maximum(r_hi - r_lo + 1, 0)
    counts = nc * nr
    a, b, c = g[:, 0], g[:, 1], g[:, 2]
    det = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    usable = (counts > 0) & (np.abs(det) > 1e-12)  # vertical (edge-on) triangles are never the first hit
    faces = np.flatnonzero(usable)
    ends = np.cumsum(counts[faces])
    start = 0
    while start < len(faces):
        stop = int(np.searchsorted(ends, (ends[start - 1] if start else 0) + _TRIANGLE_BATCH_POINTS, "right"))
        stop = max(stop, start + 1)
        f = faces[start:stop]
        n = counts[f]
        tri = np.repeat(f, n)
        k = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)  # index inside each triangle's box
        col = c_lo[tri] + k % nc[tri]
        row = r_lo[tri] + k // nc[tri]
        x, y = col.astype(np.float64), row.astype(np.float64)
        ax, ay, bx, by, cx, cy = a[tri, 0], a[tri, 1], b[tri, 0], b[tri, 1], c[tri, 0], c[tri, 1]
        w0 = ((by - cy) * (x - cx) + (cx - bx) * (y - cy)) / det[tri]
        w1 = ((cy - ay) * (x - cx) + (ax - cx) * (y - cy)) / det[tri]
        w2 = 1.0 - w0 - w1
        hit = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
        z = triangles[tri, 0, 2] * w0 + triangles[tri, 1, 2] * w1 + triangles[tri, 2, 2] * w2
        np.maximum.at(top, (row * cols + col)[hit], z[hit])
        start = stop
    top[np.isneginf(top)] = np.nan
    return top.reshape(rows, cols)
