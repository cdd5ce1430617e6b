"""The robot as its sensors see it: covers of the FR3's visual meshes joined to its collision covers.

Depth cameras render the robot's visual meshes (franky-sim's MJCF, geom
group 2), which reach up to about 2 cm outside the collision meshes the
safety filter samples (link6's buttons, link7, the hand); LiDAR rays hit the
collision meshes. Perception's self-filter therefore needs samples on both:
`self_filter_samples` gives one `SurfaceSampleSet` whose group per link holds
the link's collision cover and, when `SelfFilterConfig.visual_geometry` is
on, the cover of its visual meshes too, so epsilon_E (the largest group's
cover radius) bounds the distance from any surface either sensor sees to a
sample.

The visual triangles come from MuJoCo's compiled MJCF, in each body's frame
(MuJoCo folds its mesh recentring into the geom pose); the MJCF body frames
are the URDF link frames pinocchio uses (the same model, checked in
tests/perception/test_visual_samples.py), so the covers move with q like the
collision ones, and the fingers slide with the gripper width along the URDF's
prismatic axes. Covers are built by `services.filter.surface_cover.cover_link`
(a proven cover radius) and cached in an .npz keyed by the triangles and the
config.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from services.filter.collision_geometry import LinkGeometry, load_collision_geometry
from services.filter.config import SurfaceSamplesConfig
from services.filter.surface_cover import LinkCover, build_link_covers, cached_covers
from services.filter.surface_samples import SurfaceSampleSet
from services.perception.config import SelfFilterConfig
from vlpsa import fr3
from vlpsa.errors import ConfigError
from vlpsa.kinematics import FR3Kinematics

VISUAL_GROUP = 2  # franky-sim's class "visual": group 2, what MuJoCo's renderer draws by default
# MJCF body -> URDF link (= pinocchio frame) where the names differ.
MJCF_TO_URDF: dict[str, str] = {
    "hand": "fr3_hand",
    "left_finger": "fr3_leftfinger",
    "right_finger": "fr3_rightfinger",
}
# Bump when the sampling or the cache layout changes: old cache files are then ignored.
CODE_VERSION = 1


def load_visual_geometry(mjcf: Path | str | None = None) -> dict[str, LinkGeometry]:
    """Every robot link's visual mesh triangles in its link frame, keyed by URDF link name.

    Raises:
        ConfigError: a visual geom is not a mesh, or its body maps to no URDF link.
    """
    import mujoco  # the model reader only; perception runs no simulation

    path = Path(mjcf) if mjcf is not None else fr3.mjcf_path()
    spec = mujoco.MjSpec.from_file(str(path))
    spec.meshdir = str(path.parent / "meshes")  # franky-sim's meshdir="assets" is relative to assets/
    model = spec.compile()
    links = set(load_collision_geometry(fr3.urdf_path()))
    parts: dict[str, list[np.ndarray]] = {}
    for g in range(model.ngeom):
        if int(model.geom_group[g]) != VISUAL_GROUP:
            continue
        body = model.body(int(model.geom_bodyid[g])).name
        link = MJCF_TO_URDF.get(body, body)
        if int(model.geom_type[g]) != int(mujoco.mjtGeom.mjGEOM_MESH):
            raise ConfigError(f"mjcf {path}: visual geom {g} of body {body!r} is not a mesh")
        if link not in links:
            raise ConfigError(f"mjcf {path}: body {body!r} has visual geoms but no URDF link {link!r}")
        mesh = int(model.geom_dataid[g])
        v0, nv = int(model.mesh_vertadr[mesh]), int(model.mesh_vertnum[mesh])
        f0, nf = int(model.mesh_faceadr[mesh]), int(model.mesh_facenum[mesh])
        rotation = np.zeros(9)
        mujoco.mju_quat2Mat(rotation, model.geom_quat[g])
        vertices = model.mesh_vert[v0 : v0 + nv].astype(np.float64) @ rotation.reshape(3, 3).T
        vertices += model.geom_pos[g]
        parts.setdefault(link, []).append(vertices[model.mesh_face[f0 : f0 + nf]])
    return {
        link: LinkGeometry(link=link, triangles=np.concatenate(tris), sources=(), descriptor=f"visual {link}")
        for link, tris in parts.items()
    }


def _cache_key(geometries: dict[str, LinkGeometry], config: SurfaceSamplesConfig) -> str:
    digest = hashlib.sha256()
    digest.update(f"visual v{CODE_VERSION} eps {config.epsilon_m!r} dense {config.dense_radius_m!r}".encode())
    for name, geometry in geometries.items():
        digest.update(f"|{name}".encode())
        digest.update(np.ascontiguousarray(geometry.triangles).tobytes())
    return digest.hexdigest()


def build_visual_covers(
    config: SurfaceSamplesConfig, mjcf: Path | str | None = None
) -> tuple[dict[str, LinkCover], bool]:
    """The per-link covers of the visual meshes, from the cache when its key matches, else built and cached.

    Returns the covers and whether they came from the cache.
    """
    geometries = load_visual_geometry(mjcf)
    key = _cache_key(geometries, config)
    path = config.resolved_cache_dir() / f"visual_samples_{key[:24]}.npz"
    return cached_covers(geometries, config, path, key, "visual samples")


def join_covers(first: dict[str, LinkCover], second: dict[str, LinkCover]) -> dict[str, LinkCover]:
    """Per link (first's order, then links only second has): both point sets, the larger cover radius."""
    out = dict(first)
    for name, cover in second.items():
        if name not in out:
            out[name] = cover
            continue
        own = out[name]
        out[name] = LinkCover(
            link=name,
            points=np.concatenate([own.points, cover.points]),
            cover_radius_m=max(own.cover_radius_m, cover.cover_radius_m),
            dense_count=own.dense_count + cover.dense_count,
        )
    return out


def self_filter_samples(
    config: SelfFilterConfig, kinematics: FR3Kinematics | None = None
) -> SurfaceSampleSet:
    """The samples perception excludes about: collision covers, plus visual ones when `visual_geometry`."""
    if not config.visual_geometry:
        return SurfaceSampleSet.from_config(config.samples, kinematics)
    collision, cached = build_link_covers(config.samples)
    visual, visual_cached = build_visual_covers(config.samples)
    joined = join_covers(collision, visual)
    geometries = load_collision_geometry(fr3.urdf_path())
    covers = {name: joined[name] for name in geometries if name in joined}  # URDF (chain) order
    axes = {n: g.prismatic_axis for n, g in geometries.items() if g.prismatic_axis is not None}
    return SurfaceSampleSet(
        covers,
        kinematics or FR3Kinematics(),
        epsilon_m=config.samples.epsilon_m,
        finger_axes=axes,
        loaded_from_cache=cached and visual_cached,
    )
