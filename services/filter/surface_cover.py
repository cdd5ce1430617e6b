"""Epsilon-cover of each FR3 collision link, with a proven cover radius, and its disk cache.

A cover of a surface S with radius r is a point set Y such that every point
of S lies within r of some y in Y (paper: the sampling condition). It is
built in two steps, each with its own radius, so the bound holds on the
continuous surface and not only on the points it was checked at:

1. Dense set D: every triangle is cut by longest-edge bisection until no
   edge is longer than sqrt(3) * delta (delta = `dense_radius_m`), and D is
   the vertex set. Every point of a triangle lies within (longest edge) /
   sqrt(3) of one of its vertices (the circumradius for an acute triangle,
   at most half the longest edge otherwise), so D covers S with radius delta.
2. Farthest-point sampling (FPS) picks Y from D until every point of D lies
   within epsilon - delta of Y (the measured radius r_D).

By the triangle inequality Y covers S with radius r_D + delta <= epsilon;
`LinkCover.cover_radius_m` reports that bound. Covers are cached in an
.npz keyed by the geometry, the config and `CODE_VERSION`.
"""

from __future__ import annotations

import hashlib
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from services.filter.collision_geometry import LinkGeometry, box_triangles, load_collision_geometry
from services.filter.config import SurfaceSamplesConfig
from vlpsa import fr3

log = logging.getLogger(__name__)

# Bump when the sampling or the cache layout changes: old cache files are then ignored.
# 2: deterministic bisection dense set and FPS to epsilon - dense radius (proven bound).
CODE_VERSION = 2


@dataclass(frozen=True, kw_only=True)
class LinkCover:
    """Samples of one link.

    Attributes:
        link: pinocchio frame name.
        points: (K, 3) m in the link frame.
        cover_radius_m: proven cover radius of the link's surface, dense radius +
            the FPS radius over the dense set (m), <= epsilon.
        dense_count: number of dense points FPS chose from.
    """

    link: str
    points: np.ndarray
    cover_radius_m: float
    dense_count: int


def sample_surface(triangles: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 3) random points uniform in area on the triangles (T, 3, 3) (for checking covers)."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    picks = rng.choice(len(triangles), size=count, p=areas / areas.sum())
    r1 = np.sqrt(rng.random(count))[:, None]
    r2 = rng.random(count)[:, None]
    return (1 - r1) * a[picks] + r1 * (1 - r2) * b[picks] + r1 * r2 * c[picks]


def surface_area(triangles: np.ndarray) -> float:
    """Total area (m^2) of the triangles (T, 3, 3)."""
    edges1, edges2 = triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    return float(0.5 * np.linalg.norm(np.cross(edges1, edges2), axis=1).sum())


def bisect_to_edge(triangles: np.ndarray, max_edge_m: float) -> np.ndarray:
    """(T', 3, 3): triangles (T, 3, 3) halved at their longest edge until no edge exceeds max_edge_m."""
    if not max_edge_m > 0.0:
        raise ValueError(f"bisect_to_edge: max_edge_m must be > 0, got {max_edge_m!r}")
    done, work = [], np.asarray(triangles, dtype=np.float64)
    while len(work):
        # edge e opposite vertex e: |v[e+1] - v[e+2]|
        edges = np.linalg.norm(np.roll(work, -1, axis=1) - np.roll(work, -2, axis=1), axis=2)
        small = edges.max(axis=1) <= max_edge_m
        done.append(work[small])
        work, edges = work[~small], edges[~small]
        apex = np.argmax(edges, axis=1)
        rows = np.arange(len(work))
        a, b, c = (work[rows, (apex + shift) % 3] for shift in range(3))
        mid = 0.5 * (b + c)
        work = np.concatenate([np.stack([a, b, mid], axis=1), np.stack([a, mid, c], axis=1)])
    return np.concatenate(done)


MERGE_CELL_M = 1e-6  # dense vertices in one cell of this size are merged (they are within sqrt(3) um)


def dense_vertices(triangles: np.ndarray, dense_radius_m: float) -> np.ndarray:
    """(P, 3) points on the triangles such that every point of the triangles lies within dense_radius_m.

    Bisection to edges <= sqrt(3) (dense_radius_m - sqrt(3) MERGE_CELL_M) puts
    every point within that of a vertex; merging the (many shared) vertices
    per MERGE_CELL_M cell moves none by more than sqrt(3) MERGE_CELL_M.
    """
    merge = math.sqrt(3.0) * MERGE_CELL_M
    if not dense_radius_m > 2 * merge:
        raise ValueError(
            f"dense_vertices: dense_radius_m must be > {2 * merge:.2g} m, got {dense_radius_m!r}"
        )
    edge = math.sqrt(3.0) * (dense_radius_m - merge)
    vertices = bisect_to_edge(triangles, edge).reshape(-1, 3)
    cells = np.floor((vertices - vertices.min(axis=0)) / MERGE_CELL_M).astype(np.int64)
    if cells.max(initial=0) < 2**21:  # one int64 key per cell
        keys = (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]
    else:  # a link over 2 m: exact rows instead
        keys = np.ascontiguousarray(cells).view(np.dtype((np.void, 24))).ravel()
    _, first = np.unique(keys, return_index=True)
    return vertices[np.sort(first)]


def farthest_point_cover(points: np.ndarray, radius_m: float) -> tuple[np.ndarray, float]:
    """Greedy FPS over points (P, 3) until every point is within radius_m of a chosen one.

    Starts at the point farthest from the centroid, so the result is deterministic.
    Returns the chosen indices (K,) and the achieved radius over the points (m), <= radius_m.
    """
    start = int(np.argmax(np.linalg.norm(points - points.mean(axis=0), axis=1)))
    chosen = [start]
    nearest_sq = np.sum((points - points[start]) ** 2, axis=1)
    limit_sq = radius_m * radius_m
    while True:
        far = int(np.argmax(nearest_sq))
        if nearest_sq[far] <= limit_sq:
            return np.array(chosen), float(math.sqrt(nearest_sq[far]))
        chosen.append(far)
        np.minimum(nearest_sq, np.sum((points - points[far]) ** 2, axis=1), out=nearest_sq)


def cover_radius(dense: np.ndarray, samples: np.ndarray) -> float:
    """Max over dense (P, 3) of the distance to the nearest of samples (K, 3), m."""
    distances, _ = cKDTree(samples).query(dense)
    return float(distances.max())


def cover_link(geometry: LinkGeometry, config: SurfaceSamplesConfig) -> LinkCover:
    """The dense set of one link reduced by FPS to radius epsilon - dense radius (module docstring)."""
    dense = dense_vertices(geometry.triangles, config.dense_radius_m)
    indices, radius = farthest_point_cover(dense, config.epsilon_m - config.dense_radius_m)
    return LinkCover(
        link=geometry.link,
        points=dense[indices],
        cover_radius_m=radius + config.dense_radius_m,
        dense_count=len(dense),
    )


def epsilon_cover_of_box(
    half_extents: np.ndarray, epsilon: float, pose_in_hand: np.ndarray | None = None
) -> np.ndarray:
    """Samples (M, 3) in the hand frame covering a box surface with radius <= epsilon.

    Each face is cut into a grid of cells no longer than epsilon * sqrt(2) on a
    side, and a sample sits at each cell centre; every face point is then
    within half a cell diagonal (<= epsilon) of its own cell's sample, so the
    bound is exact, not a dense-sampling estimate.

    Args:
        half_extents: (3,) m, half edge lengths of the box (e.g. the grasped
            object's bounding box inflated by d).
        epsilon: cover radius, m.
        pose_in_hand: (4, 4) pose of the box centre and axes in the hand frame; identity when None.
    """
    half = np.asarray(half_extents, dtype=float)
    if half.shape != (3,) or np.any(half <= 0) or not epsilon > 0:
        raise ValueError(f"box: half_extents {half} must be 3 positives and epsilon {epsilon} > 0")
    cell = epsilon * math.sqrt(2.0)
    faces = []
    for axis in range(3):
        u, v = [k for k in range(3) if k != axis]
        nu, nv = (max(1, math.ceil(2 * half[k] / cell)) for k in (u, v))
        cu = -half[u] + (np.arange(nu) + 0.5) * (2 * half[u] / nu)
        cv = -half[v] + (np.arange(nv) + 0.5) * (2 * half[v] / nv)
        grid_u, grid_v = np.meshgrid(cu, cv, indexing="ij")
        for sign in (-1.0, 1.0):
            face = np.zeros((nu * nv, 3))
            face[:, axis] = sign * half[axis]
            face[:, u], face[:, v] = grid_u.ravel(), grid_v.ravel()
            faces.append(face)
    points = np.concatenate(faces)
    if pose_in_hand is None:
        return points
    pose = np.asarray(pose_in_hand, dtype=float)
    return points @ pose[:3, :3].T + pose[:3, 3]


def box_surface_dense(half_extents: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """(count, 3) random points uniform in area on a centred box surface (for checking covers)."""
    triangles = box_triangles(2 * np.asarray(half_extents, float))
    return sample_surface(triangles, count, np.random.default_rng(seed))


def _cache_key(geometries: dict[str, LinkGeometry], config: SurfaceSamplesConfig) -> str:
    digest = hashlib.sha256()
    digest.update(f"v{CODE_VERSION} eps {config.epsilon_m!r} dense {config.dense_radius_m!r}".encode())
    for name, geometry in geometries.items():
        digest.update(f"|{name}: {geometry.descriptor}".encode())
        for source in geometry.sources:
            digest.update(hashlib.sha256(source.read_bytes()).digest())
    return digest.hexdigest()


def _load_cache(path: Path, key: str, names: list[str], what: str) -> dict[str, LinkCover] | None:
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            if str(data["key"]) != key:
                return None
            return {
                name: LinkCover(
                    link=name,
                    points=data[f"points/{name}"],
                    cover_radius_m=float(data[f"cover/{name}"]),
                    dense_count=int(data[f"dense/{name}"]),
                )
                for name in names
            }
    except (OSError, KeyError, ValueError) as error:
        log.warning("%s cache %s unreadable (%s); rebuilding", what, path, error)
        return None


def cached_covers(
    geometries: dict[str, LinkGeometry], config: SurfaceSamplesConfig, path: Path, key: str, what: str
) -> tuple[dict[str, LinkCover], bool]:
    """The covers of `geometries` from the .npz at `path` when its key is `key`, else built and written there.

    Returns the covers (in `geometries`' order) and whether they came from the cache.
    """
    cached = _load_cache(path, key, list(geometries), what)
    if cached is not None:
        return cached, True
    start = time.perf_counter()
    covers = {name: cover_link(g, config) for name, g in geometries.items()}
    log.info("built %s (eps %.3f m) in %.2f s", what, config.epsilon_m, time.perf_counter() - start)
    arrays: dict[str, np.ndarray] = {"key": np.array(key)}
    for name, cover in covers.items():
        arrays[f"points/{name}"] = cover.points
        arrays[f"cover/{name}"] = np.array(cover.cover_radius_m)
        arrays[f"dense/{name}"] = np.array(cover.dense_count)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)
    return covers, False


def build_link_covers(
    config: SurfaceSamplesConfig, urdf: Path | str | None = None
) -> tuple[dict[str, LinkCover], bool]:
    """The per-link covers, from the cache when its key matches, else built and cached.

    Returns the covers (URDF link order) and whether they came from the cache.
    """
    geometries = load_collision_geometry(urdf if urdf is not None else fr3.urdf_path())
    key = _cache_key(geometries, config)
    path = config.resolved_cache_dir() / f"surface_samples_{key[:24]}.npz"
    return cached_covers(geometries, config, path, key, "surface samples")
