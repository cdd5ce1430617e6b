"""RerunLogger: an episode as a Rerun recording (.rrd) on a "sim_time" timeline.

The FR3 is drawn with franky-sim's URDF visual meshes, loaded by Rerun's URDF
support (`rr.urdf.UrdfTree`) and moved by one named-frame Transform3D per link
(parent link -> link, as a URDF joint would); `RerunConfig.robot_meshes=False`
draws a link skeleton instead (points + line strip, a few hundred bytes a tick).

Entity layout: `robot/...` (the arm), `robot/held_object` (the held object's volume,
in the hand's frame), `world/scene/<id>` (obstacles), `world/occupancy` (occupied
voxels), `world/field/level_<i>` (a horizontal slice of each field level, points
coloured by h), `world/samples` (the robot's surface samples coloured by h),
`world/action_chunk/{path,waypoints}` (the policy's nominal path),
`world/executed/seg_<k>` (the filtered path the arm took), `world/collisions`,
`filter/{qd_nominal,qd_command}/j<i>`, `filter/{intervention_norm,min_h}` (plots)
and `events` (text log).

The recording goes to the `.rrd` file and, when asked, live to a viewer:
`spawn=True` starts one, `connect_url` streams to one already running.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping, Sequence
from datetime import timedelta
from pathlib import Path

import numpy as np
import rerun as rr
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from services.recorder.config import RerunConfig, RerunViews
from vlpsa import fr3
from vlpsa.runtime.codec import stamp_to_s
from vlpsa.runtime.domain_codec import grid_from_msg
from vlpsa.runtime.foxglove_scene import KIND_KEY
from vlpsa.types import GridLevel
from vlpsa.v1 import field_pb2, filter_pb2

_log = logging.getLogger(__name__)

TIMELINE = "sim_time"
ROOT_FRAME = "tf#/"  # Rerun's implicit frame of the entity root; the world of every entity
ROBOT_PREFIX = "robot"
SCENE_PATH = "world/scene"
# Bounds on what arbitrary names in messages can make the logger keep (a fuzzed frame_id or entity
# id each): distinct warnings, and scene entities drawn (a real scene has tens).
MAX_WARNED_KEYS = 64
MAX_SCENE_ENTITIES = 1024
# franky-sim MJCF body name -> URDF link name where they differ (same frames: fr3.xml and fr3.urdf).
URDF_LINK_OF_BODY: dict[str, str] = {
    fr3.HAND_BODY: "fr3_hand",
    fr3.FINGER_BODIES[0]: "fr3_leftfinger",
    fr3.FINGER_BODIES[1]: "fr3_rightfinger",
}
_SKELETON_CHAIN: tuple[str, ...] = (*fr3.LINK_NAMES, "fr3_hand")
_IDENTITY = (np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))

LinkPose = tuple[np.ndarray, np.ndarray]  # position (3,) m, quaternion (4,) [w, x, y, z]


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions [w, x, y, z]."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """v (3,) rotated by unit quaternion q [w, x, y, z]: v + 2w (u x v) + 2 u x (u x v)."""
    w, x, y, z = q
    vx, vy, vz = v
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return np.array(
        [
            vx + w * tx + (y * tz - z * ty),
            vy + w * ty + (z * tx - x * tz),
            vz + w * tz + (x * ty - y * tx),
        ]
    )


def quat_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF rpy (rad; R = Rz(yaw) Ry(pitch) Rx(roll)) as a quaternion [w, x, y, z]."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def compose(a: LinkPose, b: LinkPose) -> LinkPose:
    """Pose b (given in frame a) expressed in a's frame of reference: a * b."""
    return a[0] + _rotate(a[1], b[0]), _quat_mul(a[1], b[1])


def relative_pose(parent: LinkPose, child: LinkPose) -> LinkPose:
    """Pose of `child` in the frame of `parent`, both given in one common frame: parent^-1 * child."""
    p_pos, p_quat = parent
    q_inv = np.array([p_quat[0], -p_quat[1], -p_quat[2], -p_quat[3]])
    return _rotate(q_inv, child[0] - p_pos), _quat_mul(q_inv, child[1])


def _rgba8(color: Color) -> list[int]:
    return [round(255 * min(max(c, 0.0), 1.0)) for c in (color.r, color.g, color.b, color.a)]


def _xyzw(q: Quaternion) -> list[float]:
    return [q.x, q.y, q.z, q.w]


HAND_FRAME = "fr3_hand"  # the URDF link (and Rerun frame) a held object moves with
_H_NEGATIVE = np.array([230, 30, 30], dtype=np.float32)  # inside the buffer: h < 0
_H_LOW = np.array([255, 200, 0], dtype=np.float32)  # h = 0
_H_HIGH = np.array([40, 170, 90], dtype=np.float32)  # h >= RerunViews.h_color_range
_H_UNKNOWN = np.array([150, 150, 150], dtype=np.float32)  # outside every level / no field


def h_colors(h: np.ndarray, h_range: float) -> np.ndarray:
    """RGB8 (N, 3) of h values: red below 0, yellow at 0 to green at `h_range`, grey for NaN."""
    h = np.asarray(h, dtype=np.float32).reshape(-1)
    t = np.clip(np.nan_to_num(h) / h_range, 0.0, 1.0)[:, None]
    rgb = (1.0 - t) * _H_LOW + t * _H_HIGH
    rgb[h < 0.0] = _H_NEGATIVE
    rgb[~np.isfinite(h)] = _H_UNKNOWN
    return rgb.astype(np.uint8)


def sample_level(level: GridLevel, points: np.ndarray) -> np.ndarray:
    """Trilinear interpolation of `level` at points (N, 3) m; NaN outside its cell centres."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    u = (pts - np.asarray(level.origin, dtype=np.float64)) / level.spacing_m
    shape = np.array(level.shape)
    inside = np.all((u >= 0.0) & (u <= shape - 1), axis=1)
    out = np.full(len(pts), np.nan)
    if not inside.any():
        return out
    u = u[inside]
    i0 = np.minimum(np.floor(u).astype(int), shape - 2).clip(0)
    f = u - i0
    values = np.asarray(level.values, dtype=np.float64)
    acc = np.zeros(len(u))
    for corner in range(8):
        d = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
        w = np.prod(np.where(d == 1, f, 1.0 - f), axis=1)
        idx = i0 + d
        acc += w * values[idx[:, 0], idx[:, 1], idx[:, 2]]
    out[inside] = acc
    return out


def field_h(levels: Sequence[GridLevel], points: np.ndarray) -> np.ndarray:
    """h at points (N, 3): the finest level (listed last) that holds a point; NaN outside all."""
    out = np.full(len(np.asarray(points).reshape(-1, 3)), np.nan)
    for level in levels:  # coarse first: each finer level overwrites where it is defined
        h = sample_level(level, points)
        out = np.where(np.isfinite(h), h, out)
    return out


class _RateGate:
    """Passes at most `rate_hz` times per second of sim time (None: always)."""

    def __init__(self, rate_hz: float | None) -> None:
        self._period_s = 0.0 if rate_hz is None else 1.0 / rate_hz
        self._last_s = -np.inf

    def ready(self, time_s: float) -> bool:
        if time_s < self._last_s:  # time went back (new episode / replay): restart
            self._last_s = -np.inf
        if time_s - self._last_s < self._period_s * (1.0 - 1e-6):
            return False
        self._last_s = time_s
        return True


class RerunLogger:
    """Logs robot, scene, action chunks, executed path and collisions to an `.rrd` file.

    Inputs are numpy arrays (positions in m, quaternions [w, x, y, z], all in world),
    except `log_scene`, which takes a foxglove SceneUpdate as published on SCENE.
    Every call takes the sim time `time_s` (s) and is decimated per config rate.
    With `config.enabled=False` nothing is written and every call is a cheap no-op.
    """

    def __init__(
        self,
        path_rrd: str | Path,
        config: RerunConfig,
        *,
        urdf_path: Path | None = None,
        views: RerunViews | None = None,
        spawn: bool = False,
        connect_url: str | None = None,
        recording_id: str | None = None,
    ) -> None:
        """`spawn`: start a Rerun viewer and stream to it live; `connect_url`: stream live to the
        viewer (or server) at that URL, e.g. "rerun+http://127.0.0.1:9876/proxy". The `.rrd` file
        is written in either case. `recording_id`: Rerun's (None: a new one); files of one id open
        in the viewer as one recording."""
        self.path = Path(path_rrd)
        self.config = config
        self.views = views or RerunViews()
        batching = {}
        if config.flush_tick_s is not None and not (spawn or connect_url):
            batching["batcher_config"] = rr.ChunkBatcherConfig(
                flush_tick=timedelta(seconds=config.flush_tick_s)
            )
        self._rec = rr.RecordingStream(
            config.application_id, recording_id=recording_id, default_enabled=config.enabled, **batching
        )
        self._gates = {
            name: _RateGate(getattr(config, f"{name}_rate_hz"))
            for name in ("robot", "scene", "action_chunk", "executed")
        }
        for name in ("occupancy", "field", "samples", "diagnostics"):
            self._gates[name] = _RateGate(getattr(self.views, f"{name}_rate_hz"))
        self._levels: tuple[GridLevel, ...] = ()
        self._held_key: tuple[int, float] | None = None
        self._parent_of: dict[str, str] = {}
        self._fixed_origin: dict[str, LinkPose] = {}  # child link -> its fixed joint's origin in the parent
        # child link -> (parent frame, times s, positions (3,), quaternions xyzw (4,)) not yet sent
        self._tf_rows: dict[str, tuple[str, list[float], list[np.ndarray], list[np.ndarray]]] = {}
        self._tf_ticks = 0
        self._root_link = ""
        self._warned: set[str] = set()
        self._scene_cache: dict[str, bytes] = {}
        self._segment: list[np.ndarray] = []
        self._segment_index = 0
        self._collisions: list[np.ndarray] = []
        if not config.enabled:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        sinks: list[rr.FileSink | rr.GrpcSink] = [rr.FileSink(self.path)]
        if spawn:
            self._rec.spawn(connect=False)  # the viewer listens on Rerun's default gRPC port
        if spawn or connect_url:
            sinks.append(rr.GrpcSink(connect_url) if connect_url else rr.GrpcSink())
        self._rec.set_sinks(*sinks)
        self._rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if config.robot_meshes:
            self._log_robot_model(urdf_path or fr3.urdf_path())

    # -- robot ---------------------------------------------------------------------------------------

    def _log_robot_model(self, urdf_path: Path) -> None:
        """Static visual meshes + URDF joint frames; the URDF root frame is placed at the world origin."""
        tree = rr.urdf.UrdfTree.from_file_path(urdf_path, entity_path_prefix=ROBOT_PREFIX)
        self._root_link = tree.root_link().name
        for joint in tree.joints():
            self._parent_of[joint.child_link] = joint.parent_link
            if joint.joint_type == "fixed":
                self._fixed_origin[joint.child_link] = (
                    np.array(joint.origin_xyz, dtype=float),
                    quat_from_rpy(*joint.origin_rpy),
                )
        visual_only = tree.stream().drop(content=f"/{ROBOT_PREFIX}/{tree.name}/collision_geometries/**")
        rr.send_chunks(visual_only, recording=self._rec)
        self._rec.log(
            f"{ROBOT_PREFIX}/tf/{self._root_link}",
            rr.Transform3D(parent_frame=ROOT_FRAME, child_frame=self._root_link),
            static=True,
        )

    def log_robot(self, time_s: float, link_poses: Mapping[str, LinkPose]) -> None:
        """Place the arm: link name (URDF or franky-sim MJCF body name) -> (position (3,), quat_wxyz (4,)).

        Each given link is moved relative to its URDF parent; a parent without a
        pose is found through fixed joints from a posed ancestor, and the URDF root
        sits at the world origin. Transforms are buffered and sent in columns every
        `robot_batch_ticks` calls (and on close): a crash loses at most that many.
        """
        if not self.config.enabled or not self._gates["robot"].ready(time_s):
            return
        poses = {
            URDF_LINK_OF_BODY.get(name, name): (np.asarray(p, dtype=float), np.asarray(q, dtype=float))
            for name, (p, q) in link_poses.items()
        }
        if not self.config.robot_meshes:
            self._rec.set_time(TIMELINE, duration=time_s)
            self._log_skeleton(poses)
            return
        for link, pose in poses.items():
            parent = ROOT_FRAME if link == self._root_link else self._parent_of.get(link)
            if parent is None:
                self._warn_once(link, "link %r is not in the URDF; not drawn", link)
                continue
            parent_pose = _IDENTITY if parent == ROOT_FRAME else self._world_pose(parent, poses)
            if parent_pose is None:
                self._warn_once(link, "parent %r of link %r has no pose; link not moved", parent, link)
                continue
            rel_pos, rel_quat = relative_pose(parent_pose, pose)
            rows = self._tf_rows.setdefault(link, (parent, [], [], []))
            rows[1].append(time_s)
            rows[2].append(rel_pos)
            rows[3].append(rel_quat[[1, 2, 3, 0]])  # Rerun wants [x, y, z, w]
        self._tf_ticks += 1
        if self._tf_ticks >= self.config.robot_batch_ticks:
            self._send_link_transforms()

    def _world_pose(self, link: str, poses: Mapping[str, LinkPose]) -> LinkPose | None:
        """A link's world pose: given, the root (world origin), or a posed ancestor + fixed joints."""
        if link in poses:
            return poses[link]
        if link == self._root_link:
            return _IDENTITY
        origin = self._fixed_origin.get(link)
        parent = self._parent_of.get(link)
        if origin is None or parent is None:
            return None
        parent_pose = self._world_pose(parent, poses)
        return None if parent_pose is None else compose(parent_pose, origin)

    def _send_link_transforms(self) -> None:
        for link, (parent, times, positions, quats) in self._tf_rows.items():
            if not times:
                continue
            self._rec.send_columns(
                f"{ROBOT_PREFIX}/tf/{link}",
                indexes=[rr.TimeColumn(TIMELINE, duration=np.array(times))],
                columns=rr.Transform3D.columns(
                    translation=np.array(positions),
                    quaternion=np.array(quats),
                    parent_frame=[parent] * len(times),
                    child_frame=[link] * len(times),
                ),
            )
            times.clear()
            positions.clear()
            quats.clear()
        self._tf_ticks = 0

    def _log_skeleton(self, poses: Mapping[str, LinkPose]) -> None:
        chain = np.array([poses[n][0] for n in _SKELETON_CHAIN if n in poses])
        if len(chain) == 0:
            return
        self._rec.log(
            f"{ROBOT_PREFIX}/skeleton/joints", rr.Points3D(chain, radii=0.03, colors=[230, 230, 230])
        )
        self._rec.log(
            f"{ROBOT_PREFIX}/skeleton/links", rr.LineStrips3D([chain], radii=0.02, colors=[200, 200, 200])
        )

    def _warn_once(self, key: str, fmt: str, *args: object) -> None:
        """Log a warning once per key, for up to MAX_WARNED_KEYS keys (then one notice, then none)."""
        if key in self._warned or len(self._warned) > MAX_WARNED_KEYS:
            return
        self._warned.add(key)
        if len(self._warned) > MAX_WARNED_KEYS:
            _log.warning("rerun: more than %d kinds of warning; no more are logged", MAX_WARNED_KEYS)
            return
        _log.warning(fmt, *args)

    # -- scene ---------------------------------------------------------------------------------------

    def log_scene(self, time_s: float, scene_update: SceneUpdate) -> None:
        """Draw a foxglove SceneUpdate: cubes, spheres, cylinders (capsules when metadata kind="capsule").

        Entities whose primitives did not change since their last log are skipped;
        deletions clear the matching entities (or the whole scene).
        """
        if not self.config.enabled:
            return
        has_deletions = len(scene_update.deletions) > 0
        if not has_deletions and not self._gates["scene"].ready(time_s):
            return
        self._rec.set_time(TIMELINE, duration=time_s)
        for deletion in scene_update.deletions:
            if deletion.type == SceneEntityDeletion.ALL:
                self._rec.log(SCENE_PATH, rr.Clear(recursive=True))
                self._scene_cache.clear()
            else:
                self._rec.log(self._scene_path(deletion.id), rr.Clear(recursive=True))
                self._scene_cache.pop(deletion.id, None)
        for entity in scene_update.entities:
            self._log_scene_entity(entity)

    @staticmethod
    def _scene_path(entity_id: str) -> str:
        return f"{SCENE_PATH}/{rr.escape_entity_path_part(entity_id)}"

    def _log_scene_entity(self, entity: SceneEntity) -> None:
        shape = b"".join(
            p.SerializeToString(deterministic=True)
            for p in (*entity.cubes, *entity.spheres, *entity.cylinders)
        )
        if self._scene_cache.get(entity.id) == shape:
            return
        if entity.id not in self._scene_cache and len(self._scene_cache) >= MAX_SCENE_ENTITIES:
            self._warn_once(
                "scene:full", "rerun: more than %d scene entities; new ones not drawn", MAX_SCENE_ENTITIES
            )
            return
        self._scene_cache[entity.id] = shape
        if entity.frame_id not in ("", "world"):
            self._warn_once(f"frame:{entity.frame_id}", "scene frame %r drawn as world", entity.frame_id)
        path = self._scene_path(entity.id)
        kind = next((kv.value for kv in entity.metadata if kv.key == KIND_KEY), "")
        for archetype in _primitives(entity, capsules=kind == "capsule"):
            self._rec.log(path, archetype)

    # -- trajectories and events -----------------------------------------------------------------------

    def log_action_chunk(self, time_s: float, positions: np.ndarray) -> None:
        """Show a chunk's end-effector waypoints, (T, 3) m in world, as a line strip + points."""
        if not self.config.enabled or not self._gates["action_chunk"].ready(time_s):
            return
        pts = np.asarray(positions, dtype=np.float32).reshape(-1, 3)
        self._rec.set_time(TIMELINE, duration=time_s)
        self._rec.log("world/action_chunk/path", rr.LineStrips3D([pts], radii=0.004, colors=[80, 200, 255]))
        self._rec.log("world/action_chunk/waypoints", rr.Points3D(pts, radii=0.008, colors=[80, 200, 255]))

    def log_executed(self, time_s: float, tcp_position: np.ndarray) -> None:
        """Append the executed TCP position (3,) m to the accumulated path (decimated).

        The path is logged as segments of at most `executed_segment_points` points;
        only the open segment is re-logged, so each call costs O(segment length).
        """
        if not self.config.enabled or not self._gates["executed"].ready(time_s):
            return
        point = np.asarray(tcp_position, dtype=np.float32).reshape(3)
        self._segment.append(point)
        self._rec.set_time(TIMELINE, duration=time_s)
        self._rec.log(
            f"world/executed/seg_{self._segment_index:04d}",
            rr.LineStrips3D([np.array(self._segment)], radii=0.003, colors=[120, 255, 120]),
        )
        if len(self._segment) >= self.config.executed_segment_points:
            self._segment = [point]  # the next segment starts where this one ends
            self._segment_index += 1

    def log_collision(self, time_s: float, description: str, position: np.ndarray | None = None) -> None:
        """A WARN text entry on `events`, and a red marker at `position` (3,) m if given (never decimated)."""
        if not self.config.enabled:
            return
        self._rec.set_time(TIMELINE, duration=time_s)
        self._rec.log("events", rr.TextLog(f"collision: {description}", level=rr.TextLogLevel.WARN))
        if position is not None:
            self._collisions.append(np.asarray(position, dtype=np.float32).reshape(3))
            self._rec.log(
                "world/collisions", rr.Points3D(np.array(self._collisions), radii=0.02, colors=[255, 0, 0])
            )

    # -- perception, field and filter -------------------------------------------------------------

    def log_occupancy(self, time_s: float, grid: GridLevel, occupied_threshold: float) -> None:
        """Occupied voxels of a uint8 probability grid (cell > threshold * 255) as boxes."""
        if not self.config.enabled or not self._gates["occupancy"].ready(time_s):
            return
        values = np.asarray(grid.values)
        occupied = np.argwhere(values > occupied_threshold * 255.0)
        centers = np.asarray(grid.origin, dtype=np.float32) + grid.spacing_m * occupied.astype(np.float32)
        self._rec.set_time(TIMELINE, duration=time_s)
        self._rec.log(
            "world/occupancy",
            rr.Boxes3D(
                centers=centers,
                half_sizes=np.full((1, 3), grid.spacing_m / 2, dtype=np.float32),
                colors=[[140, 140, 200, 160]],
                fill_mode="solid",
            ),
        )

    def log_held_object(self, time_s: float, points_hand: np.ndarray | None, cover_radius_m: float) -> None:
        """The held object's volume: its samples (M, 3) m in the hand frame as balls of the cover radius.

        It is drawn in the `fr3_hand` frame, so it moves with the hand; None or no points clears it.
        Only changes are logged.
        """
        if not self.config.enabled:
            return
        pts = None if points_hand is None else np.asarray(points_hand, dtype=np.float32).reshape(-1, 3)
        key = None if pts is None or len(pts) == 0 else (hash(pts.tobytes()), float(cover_radius_m))
        if key == self._held_key:
            return
        self._held_key = key
        self._rec.set_time(TIMELINE, duration=time_s)
        if key is None:
            self._rec.log(f"{ROBOT_PREFIX}/held_object", rr.Clear(recursive=True))
            return
        self._rec.log(f"{ROBOT_PREFIX}/held_object", rr.CoordinateFrame(HAND_FRAME))
        self._rec.log(
            f"{ROBOT_PREFIX}/held_object",
            rr.Points3D(pts, radii=max(float(cover_radius_m), 0.002), colors=[255, 120, 220, 200]),
        )

    def log_occupancy_msg(self, time_s: float, msg: field_pb2.OccupancyGrid) -> None:
        """An OCCUPANCY message: its voxels and its held-object volume."""
        if not self.config.enabled:
            return
        self.log_occupancy(time_s, grid_from_msg(msg.grid, msg.data), msg.occupied_threshold)
        held = msg.held_object
        points = np.asarray(held.points, dtype=np.float64).reshape(-1, 3) if len(held.points) else None
        self.log_held_object(time_s, points, held.cover_radius_m)

    def log_field(self, time_s: float, levels: Sequence[GridLevel]) -> None:
        """Keep the field's levels (coarse first) for `log_samples`; draw a slice of each.

        Each level's slice is the cell layer nearest `views.field_slice_z_m` (world z),
        points at the cell centres coloured by h (see `h_colors`); a level that does
        not reach that height is drawn at its nearest layer.
        """
        if not self.config.enabled:
            return
        self._levels = tuple(levels)
        if not self._gates["field"].ready(time_s):
            return
        self._rec.set_time(TIMELINE, duration=time_s)
        for i, level in enumerate(self._levels):
            nx, ny, nz = level.shape
            k = int(
                np.clip(round((self.views.field_slice_z_m - level.origin[2]) / level.spacing_m), 0, nz - 1)
            )
            ii, jj = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
            xyz = np.stack([ii.ravel(), jj.ravel(), np.full(ii.size, k)], axis=1).astype(np.float32)
            centers = np.asarray(level.origin, dtype=np.float32) + level.spacing_m * xyz
            h = np.asarray(level.values[:, :, k], dtype=np.float32).ravel()
            self._rec.log(
                f"world/field/level_{i}",
                rr.Points3D(
                    centers, radii=level.spacing_m * 0.35, colors=h_colors(h, self.views.h_color_range)
                ),
            )

    def log_field_msg(self, time_s: float, msg: field_pb2.SafetyField) -> None:
        """A SAFETY_FIELD message (h as float16 or float32 per level)."""
        if not self.config.enabled:
            return
        levels = []
        for level in msg.levels:
            grid = grid_from_msg(level.grid, level.h)
            levels.append(
                GridLevel(origin=grid.origin, spacing_m=grid.spacing_m, values=grid.values.astype(np.float32))
            )
        self.log_field(time_s, levels)

    def field_h(self, points: np.ndarray) -> np.ndarray:
        """h of the last field at points (N, 3) m (finest level holding each point); NaN without one."""
        return field_h(self._levels, points)

    def log_samples(
        self, time_s: float, points: np.ndarray | Callable[[], np.ndarray], h: np.ndarray | None = None
    ) -> None:
        """The robot's surface samples (N, 3) m in world coloured by h (default: the last field's).

        `points` may be a function returning them, called only when a sample view is due
        (e.g. `lambda: samples.points_world(q)` of the filter's SurfaceSampleSet).
        """
        if not self.config.enabled or not self._gates["samples"].ready(time_s):
            return
        pts = np.asarray(points() if callable(points) else points, dtype=np.float64).reshape(-1, 3)
        values = self.field_h(pts) if h is None else np.asarray(h, dtype=np.float64).reshape(-1)
        if len(values) != len(pts):
            raise ValueError(f"log_samples: {len(pts)} points but {len(values)} h values")
        self._rec.set_time(TIMELINE, duration=time_s)
        self._rec.log(
            "world/samples",
            rr.Points3D(
                pts.astype(np.float32), radii=0.006, colors=h_colors(values, self.views.h_color_range)
            ),
        )

    def log_filter_diagnostics(self, time_s: float, msg: filter_pb2.FilterDiagnostics) -> None:
        """Plots of the policy's (nominal) and the filter's (command) joint velocities, the
        intervention norm and the barrier's min h."""
        if not self.config.enabled or not self._gates["diagnostics"].ready(time_s):
            return
        self._rec.set_time(TIMELINE, duration=time_s)
        for name, values in (("qd_nominal", msg.nominal_velocity), ("qd_command", msg.command_velocity)):
            for j, v in enumerate(values):
                self._rec.log(f"filter/{name}/j{j + 1}", rr.Scalars(float(v)))
        self._rec.log("filter/intervention_norm", rr.Scalars(float(msg.intervention_norm)))
        if msg.HasField("barrier_min_h"):
            self._rec.log("filter/min_h", rr.Scalars(float(msg.barrier_min_h)))

    def log_message(self, msg: object) -> bool:
        """Route an OCCUPANCY, SAFETY_FIELD, FILTER_DIAGNOSTICS or GRASP_EVENT message to its view.

        The view's time is the message's own stamp. Returns whether the message has a view here.
        """
        if isinstance(msg, field_pb2.OccupancyGrid):
            self.log_occupancy_msg(stamp_to_s(msg.grid.stamp), msg)
        elif isinstance(msg, field_pb2.SafetyField) and msg.levels:
            self.log_field_msg(stamp_to_s(msg.levels[0].grid.stamp), msg)
        elif isinstance(msg, filter_pb2.FilterDiagnostics):
            self.log_filter_diagnostics(stamp_to_s(msg.header.stamp), msg)
        elif isinstance(msg, filter_pb2.GraspEvent):
            pts = np.asarray(msg.samples.points, dtype=np.float64).reshape(-1, 3)
            in_hand = msg.samples.header.frame_id in (HAND_FRAME, "")
            if msg.grasped and in_hand and len(pts):
                self.log_held_object(stamp_to_s(msg.header.stamp), pts, msg.samples.cover_radius_m)
            elif not msg.grasped:
                self.log_held_object(stamp_to_s(msg.header.stamp), None, 0.0)
        else:
            return False
        return True

    def flush(self) -> None:
        """Write what the SDK has batched so far to the .rrd file (and a live viewer)."""
        if self.config.enabled:
            self._rec.flush()

    def close(self) -> None:
        """Flush everything to the .rrd file and end the recording; idempotent."""
        if self.config.enabled:
            self._send_link_transforms()
            self._rec.flush()
            self._rec.disconnect()

    def __enter__(self) -> RerunLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _primitives(entity: SceneEntity, *, capsules: bool) -> Sequence[rr.AsComponents]:
    """The Rerun archetypes of an entity's cubes, spheres and cylinders (sizes are full extents)."""
    out: list[rr.AsComponents] = []
    if entity.cubes:
        out.append(
            rr.Boxes3D(
                centers=[[c.pose.position.x, c.pose.position.y, c.pose.position.z] for c in entity.cubes],
                half_sizes=[[c.size.x / 2, c.size.y / 2, c.size.z / 2] for c in entity.cubes],
                quaternions=[_xyzw(c.pose.orientation) for c in entity.cubes],
                colors=[_rgba8(c.color) for c in entity.cubes],
                fill_mode="solid",
            )
        )
    if entity.spheres:
        out.append(
            rr.Ellipsoids3D(
                centers=[[s.pose.position.x, s.pose.position.y, s.pose.position.z] for s in entity.spheres],
                half_sizes=[[s.size.x / 2, s.size.y / 2, s.size.z / 2] for s in entity.spheres],
                quaternions=[_xyzw(s.pose.orientation) for s in entity.spheres],
                colors=[_rgba8(s.color) for s in entity.spheres],
                fill_mode="solid",
            )
        )
    if entity.cylinders:
        cyl = entity.cylinders
        centers = [[c.pose.position.x, c.pose.position.y, c.pose.position.z] for c in cyl]
        common = {
            "lengths": [c.size.z for c in cyl],
            "radii": [c.size.x / 2 for c in cyl],
            "quaternions": [_xyzw(c.pose.orientation) for c in cyl],
            "colors": [_rgba8(c.color) for c in cyl],
            "fill_mode": "solid",
        }
        out.append(
            rr.Capsules3D(translations=centers, **common)
            if capsules
            else rr.Cylinders3D(centers=centers, **common)
        )
    return out
