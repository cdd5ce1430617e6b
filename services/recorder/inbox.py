"""The recorder's inbox: deliveries waiting to be written, measured in messages and bytes.

Zenoh's threads put every message the recorder subscribes to; the recorder's
loop takes them. When the loop falls behind (a CPU-starved box), the backlog's
size says by how much, and the recorder sheds its derived views above
`shed_above_bytes` (never the messages themselves) until the backlog is back
below half of it.
"""

from __future__ import annotations

import threading
from collections import deque

from vlpsa.runtime.bus import Delivery


class Inbox:
    """A thread-safe FIFO of deliveries with its size, peak and a shedding flag (with hysteresis)."""

    def __init__(self, shed_above_bytes: int) -> None:
        if shed_above_bytes <= 0:
            raise ValueError(f"inbox: shed_above_bytes must be > 0, got {shed_above_bytes}")
        self.shed_above_bytes = int(shed_above_bytes)
        self._items: deque[Delivery] = deque()
        self._ready = threading.Condition()
        self.bytes = 0
        self.peak_bytes = 0
        self.peak_messages = 0
        self._shedding = False

    def put(self, d: Delivery) -> None:
        with self._ready:
            self._items.append(d)
            self.bytes += len(d.payload)
            self.peak_bytes = max(self.peak_bytes, self.bytes)
            self.peak_messages = max(self.peak_messages, len(self._items))
            self._ready.notify()

    def get(self, timeout_s: float) -> Delivery | None:
        """The oldest delivery, waiting up to timeout_s for one (0: no wait); None when none came."""
        with self._ready:
            if not self._items and timeout_s > 0.0:
                self._ready.wait(timeout_s)
            if not self._items:
                return None
            d = self._items.popleft()
            self.bytes -= len(d.payload)
            return d

    def __len__(self) -> int:
        return len(self._items)

    @property
    def shedding(self) -> bool:
        """True from when the backlog exceeds shed_above_bytes until it is below half of it."""
        with self._ready:
            if self.bytes > self.shed_above_bytes:
                self._shedding = True
            elif self.bytes < self.shed_above_bytes // 2:
                self._shedding = False
            return self._shedding
