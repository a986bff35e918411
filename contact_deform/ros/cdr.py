"""A minimal little-endian CDR (XCDR1, as rmw_fastrtps writes it) writer and reader.

Only what the pre-serialised mesh messages need: primitives, strings, sequence lengths and
bulk numpy arrays. Alignment is relative to the first byte after the 4-byte encapsulation
header (00 01 00 00 = CDR little endian). Padding is written as zeros; Fast-CDR leaves it
uninitialised, so byte comparisons against ``serialize_message`` must mask ``pad`` (the
padding byte positions this writer records). No rclpy here.
"""
from __future__ import annotations

import struct

import numpy as np

from ..errors import ContactDeformError

ENCAPSULATION = b"\x00\x01\x00\x00"  # CDR_LE, options 0


class CdrError(ContactDeformError):
    """A CDR buffer is shorter than or different from what its type requires."""


class CdrWriter:
    """Appends CDR fields to a bytearray; ``pad`` lists the padding byte positions."""

    def __init__(self) -> None:
        self.buf = bytearray(ENCAPSULATION)
        self.pad: list[int] = []

    @property
    def offset(self) -> int:
        """Position relative to the alignment origin (after the encapsulation header)."""
        return len(self.buf) - 4

    def align(self, n: int) -> None:
        k = (-self.offset) % n
        if k:
            self.pad.extend(range(len(self.buf), len(self.buf) + k))
            self.buf += b"\x00" * k

    def u8(self, v: int) -> None:
        self.buf += struct.pack("<B", v)

    def boolean(self, v: bool) -> None:
        self.buf += b"\x01" if v else b"\x00"

    def i32(self, v: int) -> None:
        self.align(4)
        self.buf += struct.pack("<i", v)

    def u32(self, v: int) -> None:
        self.align(4)
        self.buf += struct.pack("<I", v)

    def f32s(self, *v: float) -> None:
        self.align(4)
        self.buf += struct.pack(f"<{len(v)}f", *v)

    def f64s(self, *v: float) -> None:
        self.align(8)
        self.buf += struct.pack(f"<{len(v)}d", *v)

    def string(self, s: str) -> None:
        b = s.encode("utf-8") + b"\x00"
        self.u32(len(b))
        self.buf += b

    def array(self, a: np.ndarray, dtype: str, align: int) -> None:
        """Bulk elements (no length): aligned only when there is at least one element."""
        a = np.ascontiguousarray(a, dtype=dtype)
        if a.size:
            self.align(align)
            self.buf += a.tobytes()

    def seq(self, a: np.ndarray, dtype: str, align: int, n: int | None = None) -> None:
        """A sequence: u32 count (n, or len(a)) then the elements."""
        a = np.asarray(a)
        self.u32(len(a) if n is None else n)
        self.array(a, dtype, align)

    def header(self, sec: int, nsec: int, frame_id: str) -> None:
        """std_msgs/Header (builtin_interfaces/Time + string)."""
        self.i32(sec)
        self.u32(nsec)
        self.string(frame_id)

    def getvalue(self) -> bytes:
        return bytes(self.buf)


class CdrReader:
    """Reads CDR fields from a bytes-like buffer (for raw subscriptions and tests)."""

    def __init__(self, data: bytes) -> None:
        self.data = memoryview(data)
        if len(data) < 4 or bytes(self.data[:2]) not in (b"\x00\x01",):
            raise CdrError(f"expected a CDR little-endian encapsulation header 00 01, "
                           f"found {bytes(self.data[:2]).hex() or 'nothing'}")
        self.pos = 4

    def _need(self, n: int) -> None:
        if self.pos + n > len(self.data):
            raise CdrError(f"buffer too short: need {self.pos + n} bytes, have {len(self.data)}")

    def align(self, n: int) -> None:
        self.pos += (-(self.pos - 4)) % n

    def _unpack(self, fmt: str, size: int, align: int):
        self.align(align)
        self._need(size)
        v = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return v

    def u8(self) -> int:
        return self._unpack("<B", 1, 1)[0]

    def i32(self) -> int:
        return self._unpack("<i", 4, 4)[0]

    def u32(self) -> int:
        return self._unpack("<I", 4, 4)[0]

    def f64s(self, n: int) -> tuple:
        return self._unpack(f"<{n}d", 8 * n, 8)

    def f32s(self, n: int) -> tuple:
        return self._unpack(f"<{n}f", 4 * n, 4)

    def string(self) -> str:
        n = self.u32()
        self._need(n)
        s = bytes(self.data[self.pos:self.pos + n - 1]).decode("utf-8") if n else ""
        self.pos += n
        return s

    def array(self, n: int, dtype: str, align: int) -> np.ndarray:
        size = np.dtype(dtype).itemsize * n
        if n:
            self.align(align)
        self._need(size)
        a = np.frombuffer(self.data[self.pos:self.pos + size], dtype=dtype)
        self.pos += size
        return a

    def header(self) -> tuple[int, int, str]:
        return self.i32(), self.u32(), self.string()
