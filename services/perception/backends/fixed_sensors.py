"""The per-cell footprints of LiDARs that do not move (kernels/footprints.py), one table a sensor.

A LiDAR's table is built the second time it reports the same pose, layout and table shape (one
that moves every frame never pays for one) and kept while they stay the same;
the culled update then reads it in place of the per-cell geometry. 16 bytes a cell of the grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from services.perception.kernels.footprints import Footprints, build_footprints, vec4s
from services.perception.kernels.grid import DeviceGrid
from services.perception.kernels.projection import Lidar, Rigid, SeeThrough


@dataclass
class _Seen:
    key: bytes
    footprints: Footprints | None = None


class FixedSensors:
    """Footprint tables of the LiDARs that have not moved, by sensor name."""

    def __init__(self, grid: DeviceGrid, device: wp.Device) -> None:
        self._grid, self._device = grid, device
        self._seen: dict[str, _Seen] = {}
        self.built = 0
        """Tables built so far (a sensor that moves and stops again builds a new one)."""

    def footprints(
        self,
        name: str,
        world_T_sensor: np.ndarray,
        model: np.ndarray,
        sensor: Lidar,
        to_sensor: Rigid,
        test: SeeThrough,
        table_shape: tuple[int, int],
    ) -> Footprints | None:
        """The table of sensor `name` at this pose, or None the first time it is seen there.

        model: what else fixes the footprints (the LiDAR's layout), as an array.
        """
        key = b"".join(
            np.ascontiguousarray(a, dtype=np.float64).tobytes()
            for a in (world_T_sensor, model, np.asarray(table_shape))
        )
        seen = self._seen.get(name)
        if seen is None or seen.key != key:
            self._seen[name] = _Seen(key)  # moved (or new): the per-cell path until it stays put
            return None
        if seen.footprints is None:
            seen.footprints = self._build(sensor, to_sensor, test, table_shape)
            self.built += 1
        return seen.footprints

    def _build(
        self, sensor: Lidar, to_sensor: Rigid, test: SeeThrough, table_shape: tuple[int, int]
    ) -> Footprints:
        n = self._grid.log_odds.size
        fp = Footprints()
        fp.first = wp.empty(n, dtype=wp.int32, device=self._device)
        fp.span = wp.empty(n, dtype=vec4s, device=self._device)
        fp.limit = wp.empty(n, dtype=wp.float32, device=self._device)
        rows, columns = table_shape
        inputs = [to_sensor, sensor, test, self._grid, int(rows), int(columns), fp]
        wp.launch(build_footprints, dim=n, inputs=inputs, device=self._device)
        return fp
