"""The project side of the `vlpsa` arms: services/filter's SafetyFilter on the Panda, behind a pipe.

Runs under the main project's venv (`/work/main/.venv`: pinocchio, warp, daqp, numpy 2), started by
vlpsa_arm.FilterClient with the repository root as working directory; the harness venv (numpy 1.26,
robosuite) cannot import the filter. Requests and replies are length-prefixed pickles of builtin
types (arrays as (dtype, shape, bytes)), so neither side depends on the other's numpy.

Requests (dict with "op"):
- setup: urdf, base_pose, epsilon_m, cache_dir -> FR3Kinematics on the Panda URDF, its surface
  samples (services.filter.surface_cover, cached), FieldBarrier + SafetyFilter (`filter_config`).
- field: occupancy (bool grid), origin, spacing_m, fine_lo, fine_size -> the dual-grid Poisson field
  (services.poisson.dual_grid.DualGridSolver, multigrid on the warp CPU device), set on the barrier.
- grasp: name, pose_in_hand, half_extents -> the box inflated by `GRASP_INFLATION_M`, covered by
  `epsilon_cover_of_box` at epsilon, added as held-object samples (services/sim's rule); release.
- tick: t, q, qd, width, chunk (None or an EE_POSE_DELTA chunk) [, explain] -> SafetyFilter.step:
  qd_cmd and the tick's diagnostics (with explain, the barrier rows tight at the command and the
  terms of their right-hand sides, `binding_rows`).
- query: points -> composed h there; samples: q -> sample points and groups (tests).
"""

from __future__ import annotations

import math
import pickle
import struct
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

GRASP_INFLATION_M = 0.01  # d of services.sim.config.SimConfig.grasp_inflation_m
CONTROL_DT_S = 0.01  # 100 Hz filter ticks
STALE_MARGIN_PER_S = 0.0
"""The field is the scene's ground truth, static, and stamped at every tick (age 0): it never ages, so
no stale margin applies. The default (0.0625 m^2/s) also puts -rate in every row's drift, whatever the
age, which holds every sample at h >= rate / alpha = 0.0125 m^2 (about 5 cm above the 2 cm buffer at
this field's 0.22-0.25 m slope): the hand stopped 7 cm above the grasp point."""


def encode(a: np.ndarray) -> tuple[str, tuple[int, ...], bytes]:
    arr = np.ascontiguousarray(a)
    return (arr.dtype.str, tuple(arr.shape), arr.tobytes())


def decode(t: Any) -> np.ndarray:
    dtype, shape, raw = t
    return np.frombuffer(raw, dtype=np.dtype(dtype)).reshape(shape).copy()


def read_message(stream: Any) -> Any:
    head = stream.read(4)
    if len(head) < 4:
        return None
    (n,) = struct.unpack("<I", head)
    return pickle.loads(stream.read(n))


def write_message(stream: Any, obj: Any) -> None:
    data = pickle.dumps(obj, protocol=4)
    stream.write(struct.pack("<I", len(data)) + data)
    stream.flush()


def filter_config(epsilon_m: float, cache_dir: str) -> Any:
    """The one filter configuration of every suite: the project's defaults, 100 Hz, barrier on."""
    from services.filter.config import BarrierConfig, FilterConfig, SurfaceSamplesConfig

    samples = SurfaceSamplesConfig(epsilon_m=epsilon_m, cache_dir=cache_dir)
    barrier = BarrierConfig(enabled=True, samples=samples, stale_margin_per_s=STALE_MARGIN_PER_S)
    return FilterConfig(control_dt_s=CONTROL_DT_S, barrier=barrier)


class FilterServer:
    """State of one client: the filter, its barrier and the current field."""

    def __init__(self) -> None:
        self.filter: Any = None
        self.kinematics: Any = None
        self.barrier: Any = None
        self.field: Any = None
        self.epsilon_m = 0.02
        self.pending: tuple[np.ndarray, str] | None = None
        self._solver: Any = None
        self._urdf_key: tuple[str, bytes] | None = None

    def handle(self, req: dict[str, Any]) -> dict[str, Any]:
        return getattr(self, f"op_{req['op']}")(req)

    def op_setup(self, req: dict[str, Any]) -> dict[str, Any]:
        from services.filter.field_barrier import FieldBarrier
        from services.filter.safety_filter import SafetyFilter
        from services.filter.surface_samples import SurfaceSampleSet
        from vlpsa.kinematics import FR3Kinematics

        self.epsilon_m = float(req["epsilon_m"])
        cfg = filter_config(self.epsilon_m, req["cache_dir"])
        urdf = req["urdf"]
        self.kinematics = kin = FR3Kinematics(urdf=urdf, base_pose=decode(req["base_pose"]))
        samples = SurfaceSampleSet.from_config(cfg.barrier.samples, kin, urdf=urdf)
        self.barrier = FieldBarrier(cfg.barrier, kin, samples=samples)
        self.filter = SafetyFilter(cfg, kin, barriers=[self.barrier])
        self.pending = None
        if self.field is not None:
            self.barrier.set_field(*self.field)
        return {
            "n_samples": samples.count,
            "cover_radius_m": samples.cover_radius_m,
            "groups": samples.group_names,
        }

    def op_field(self, req: dict[str, Any]) -> dict[str, Any]:
        from services.poisson.config import DualGridConfig, PoissonConfig
        from services.poisson.dual_grid import DualGridSolver
        from vlpsa.types import GridLevel

        grid = DualGridConfig(
            fine_min_corner_m=tuple(float(v) for v in req["fine_lo"]),
            fine_size_m=tuple(float(v) for v in req["fine_size"]),
        )
        poisson = PoissonConfig(epsilon_m=self.epsilon_m)
        # a fresh solver per scene: no warm start and no dh/dt across episodes (static scenes)
        self._solver = DualGridSolver(poisson=poisson, grid=grid, solver="multigrid", device="cpu")
        occ = GridLevel(
            origin=decode(req["origin"]), spacing_m=float(req["spacing_m"]), values=decode(req["occupancy"])
        )
        start = time.perf_counter()
        solved = self._solver.solve(occ, stamp_s=0.0)
        levels = tuple(level.field for level in solved.levels)
        gaps = tuple(level.gap for level in solved.levels)
        self.field = (levels, gaps)
        if self.barrier is not None:
            self.barrier.set_field(levels, gaps)
        return {
            "solve_ms": (time.perf_counter() - start) * 1e3,
            "iterations": [lv.iterations for lv in solved.levels],
            "converged": all(lv.converged for lv in solved.levels),
            "shapes": [tuple(f.shape) for f in levels],
            "h_max": max(float(f.h.numpy().max()) for f in levels),
        }

    def op_grasp(self, req: dict[str, Any]) -> dict[str, Any]:
        """Cover the inflated box; the samples join at the first tick where they are all clear."""
        from services.filter.surface_samples import epsilon_cover_of_box

        half = decode(req["half_extents"]) + GRASP_INFLATION_M
        points = epsilon_cover_of_box(half, self.epsilon_m, decode(req["pose_in_hand"]))
        self.barrier.samples.clear_held_object()
        self.pending = (points, req["name"])
        return {"n_points": int(points.shape[0]), "n_samples": self.barrier.samples.count}

    def _inject_if_clear(self, q: np.ndarray) -> bool:
        """Add the pending held-object samples once every one has h > the clearance margin at q.

        Proposition 1 of the paper assumes the bounding box is clear of the occupancy at injection;
        an object lifted off its support is not (its box sits in the support's buffer), so injection
        waits until the box has left it.
        """
        from services.poisson.queries import sample_dual
        from vlpsa.kinematics import HAND_FRAME

        points, name = self.pending
        position, rotation = self.kinematics.frame_pose(q, HAND_FRAME)
        levels = self.field[0]
        world = points @ rotation.T + position
        h = sample_dual(
            levels[0], levels[1] if len(levels) > 1 else None, world, "tricubic"
        ).composed.h.numpy()
        if float(h.min()) <= self.barrier.config.clearance_margin:
            return False
        self.barrier.samples.add_held_object(points, name, self.epsilon_m)
        self.pending = None
        return True

    def op_release(self, req: dict[str, Any]) -> dict[str, Any]:
        self.barrier.samples.clear_held_object()
        self.pending = None
        return {"n_samples": self.barrier.samples.count}

    def op_reset(self, req: dict[str, Any]) -> dict[str, Any]:
        self.filter.reset()
        self.barrier.samples.clear_held_object()
        self.pending = None
        return {}

    def op_tick(self, req: dict[str, Any]) -> dict[str, Any]:
        from vlpsa.types import ActionChunk, ActionSpace, Pose

        chunk = req.get("chunk")
        if chunk is not None:
            chunk = ActionChunk(
                start_time_s=float(chunk["start"]),
                dt_s=float(chunk["dt"]),
                actions=decode(chunk["actions"]),
                space=ActionSpace.EE_POSE_DELTA,
                reference_tcp=Pose(position=decode(chunk["ref_pos"]), quat_wxyz=decode(chunk["ref_quat"])),
            )
            self._chunk = chunk
        t = float(req["t"])
        qd_prev = self.filter._qd_last if self.filter._qd_last is not None else decode(req["qd"])
        injected = self.pending is not None and self._inject_if_clear(decode(req["q"]))
        out = self.filter.step(
            t, decode(req["q"]), decode(req["qd"]), getattr(self, "_chunk", None), t, float(req["width"])
        )
        d = out.diagnostics
        return {
            "qd": encode(out.qd_cmd),
            "status": str(d.status),
            "detail": d.detail,
            "min_h": float(d.barrier_min_h),
            "rows_used": int(d.barrier_rows_used),
            "intervention": float(d.intervention_norm) if math.isfinite(d.intervention_norm) else 0.0,
            "pos_err": float(d.position_error_m),
            "min_h_groups": {k: float(v) for k, v in d.barrier_min_h_per_group.items()},
            "active": dict(d.active_blocks),
            "injected": injected,
            "binding": binding_rows(self.barrier, out.qd_cmd, qd_prev) if req.get("explain") else [],
            "pending": self.pending is not None,
        }

    def op_query(self, req: dict[str, Any]) -> dict[str, Any]:
        from services.poisson.queries import sample_dual

        levels = self.field[0]
        sample = sample_dual(
            levels[0], levels[1] if len(levels) > 1 else None, decode(req["points"]), "tricubic"
        )
        return {"h": encode(sample.composed.h.numpy().astype(np.float64))}

    def op_samples(self, req: dict[str, Any]) -> dict[str, Any]:
        samples = self.barrier.samples
        if req.get("width") is not None:
            samples.set_gripper_width(float(req["width"]))
        q = decode(req["q"])
        pts = samples.points_world(q)
        tcp_pos, tcp_rot = self.kinematics.tcp_pose(q)
        return {
            "points": encode(pts),
            "tcp_pos": encode(tcp_pos),
            "tcp_rot": encode(tcp_rot),
            "groups": list(samples.group_names),
            "index": encode(samples.link_index),
        }


def binding_rows(barrier: Any, qd: np.ndarray, qd_prev: np.ndarray) -> list[dict[str, Any]]:
    """The barrier rows tight (within 1e-6) at the command qd, each with the terms of its right-hand side.

    Per row (services.filter.barrier_kernels.row_rhs): level, sample group and index, world point,
    composed h and the level's h_l, x = h + Delta_l = 2 h - h_l, s . qd_prev (`along`), the braking
    margin b = max(-along, 0)^2 / (2 share sum |s_k| qdd_max_k), the rows' margin m (stale +
    clearance), the stale rate r, rhs, and `drift` backed out of rhs = alpha (x - m - b) + drift - r
    (exact unless a cap raised the rhs).
    """
    rows = barrier.point_barrier.compute_qp_inequalities(None, CONTROL_DT_S)
    if rows is None:
        return []
    from vlpsa import fr3

    _, n_points = barrier.point_barrier.shape
    samples = barrier.samples
    config = barrier.config
    scalars = barrier.row_scalars(CONTROL_DT_S)
    sampled = barrier._rows_kernel._host_sampled  # the last update's points and level values
    stale = barrier.last_update.stale_margin if barrier.last_update is not None else 0.0
    row_points = np.flatnonzero(samples.point_joint > 0)
    names, link = samples.group_names, samples.link_index
    tight = np.flatnonzero(rows.G[:, :7] @ qd - rows.h > -1e-6)
    qdd_max = np.asarray(fr3.QDD_MAX, dtype=np.float64)
    out = []
    for r in tight:
        level, k = divmod(int(r), n_points)
        n = int(row_points[k])
        s = -rows.G[r, :7]
        h = float(sampled.h[n]) + stale
        h_l = float(sampled.level_h[level, n])
        x = 2.0 * h - h_l
        along = float(s @ qd_prev)
        share = config.braking_share * float(np.abs(s) @ qdd_max)
        brake = max(-along, 0.0) ** 2 / (2.0 * share) if share > 0 else 0.0
        rhs = float(rows.h[r])
        alpha = config.alpha_per_s
        drift = rhs - alpha * (x - scalars.margin - brake) + scalars.stale_rate_per_s
        out.append(
            {
                "level": level,
                "group": names[link[n]],
                "sample": n,
                "point": [float(v) for v in sampled.points[n]],
                "h": h,
                "h_level": h_l,
                "x": x,
                "along": along,
                "brake": brake,
                "margin": float(scalars.margin),
                "stale_rate": float(scalars.stale_rate_per_s),
                "rhs": rhs,
                "drift": drift,
                "s_norm": float(np.linalg.norm(s)),
            }
        )
    return out


def main() -> int:
    import logging
    import os

    # the protocol gets its own copy of fd 1; fd 1 itself (prints, C libraries) goes to stderr
    stdout = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    stdin = sys.stdin.buffer
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    import warp as wp

    wp.config.quiet = True
    wp.init()
    server = FilterServer()
    while True:
        req = read_message(stdin)
        if req is None or req.get("op") == "quit":
            return 0
        try:
            reply = {"ok": True, **server.handle(req)}
        except Exception as exc:  # the client raises it on its side
            import traceback

            reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}", "trace": traceback.format_exc()}
        write_message(stdout, reply)


if __name__ == "__main__":
    sys.path.insert(0, str(Path.cwd()))
    raise SystemExit(main())
