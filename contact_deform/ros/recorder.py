"""Background MCAP recording for the node: a bounded queue and one writer thread.

The simulation thread only enqueues bytes it already has (``write`` never blocks and never
raises); the writer thread appends them to a BagWriter and flushes at least every
``flush_period`` seconds, so a SIGKILL loses at most that much. An I/O error (full disk,
unwritable path) stops the recording with ``error`` set; the caller keeps simulating.
"""
from __future__ import annotations

import queue
import threading
import time

from ..errors import BagError
from .bag import BagWriter


class Recorder:
    def __init__(self, path: str, *, compression: str = "none", max_messages: int = 2048,
                 max_bytes: int = 256 << 20, flush_period: float = 1.0,
                 overwrite: bool = False) -> None:
        """Opens the bag now (BagError / OSError if it cannot be created)."""
        self.path = path
        self._bag = BagWriter(path, compression=compression, overwrite=overwrite)
        self._q: queue.Queue = queue.Queue()
        self._max_messages, self._max_bytes = max_messages, max_bytes
        self._queued_bytes = 0
        self._lock = threading.Lock()
        self._flush_period = flush_period
        self.written = 0
        self.dropped = 0
        self.error: str | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="contact_deform-recorder",
                                        daemon=True)
        self._thread.start()

    # ---- producer side (any thread) ------------------------------------------------------
    def add_topic(self, topic: str, type_name: str, qos: dict) -> None:
        self._q.put(("topic", topic, type_name, qos))

    def write(self, topic: str, data: bytes, log_time_ns: int) -> bool:
        """Queue one message; False (counted in ``dropped``) when stopped or over the bound."""
        if self.error is not None or self._closed:
            self.dropped += 1
            return False
        with self._lock:
            if self._q.qsize() >= self._max_messages or \
                    self._queued_bytes + len(data) > self._max_bytes:
                self.dropped += 1
                return False
            self._queued_bytes += len(data)
        self._q.put(("msg", topic, data, int(log_time_ns)))
        return True

    @property
    def state(self) -> str:
        if self.error:
            return f"stopped: {self.error}"
        return "closed" if self._closed else "recording"

    def status(self) -> dict[str, str]:
        return {"recording": self.state, "recorded": str(self.written),
                "record_dropped": str(self.dropped), "record_queue": str(self._q.qsize())}

    def close(self, timeout: float = 30.0) -> None:
        """Drain the queue, finish the bag (summary + metadata.yaml). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._q.put(("close",))
        self._thread.join(timeout)

    # ---- writer thread ---------------------------------------------------------------------
    def _run(self) -> None:
        last_flush = time.monotonic()
        while True:
            try:
                item = self._q.get(timeout=self._flush_period / 2)
            except queue.Empty:
                item = None
            try:
                if item is not None and item[0] == "close":
                    self._bag.finish()
                    return
                if item is not None and self.error is None:
                    if item[0] == "topic":
                        self._bag.add_topic(item[1], item[2], item[3])
                    else:
                        with self._lock:
                            self._queued_bytes -= len(item[2])
                        self._bag.write(item[1], item[2], item[3])
                        self.written += 1
                if self.error is None and time.monotonic() - last_flush >= self._flush_period:
                    self._bag.flush()
                    last_flush = time.monotonic()
            except (OSError, BagError, ValueError) as e:
                if self.error is None:
                    self.error = f"{type(e).__name__}: {e}"
                if item is not None and item[0] == "close":
                    return
