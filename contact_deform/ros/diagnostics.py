"""diagnostic_msgs/DiagnosticArray as pre-serialised CDR (no rclpy)."""
from __future__ import annotations

from .cdr import CdrWriter

OK, WARN, ERROR, STALE = 0, 1, 2, 3


def _text(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v)


def diagnostic_array(sec: int, nsec: int, statuses: list[tuple[int, str, str, dict]],
                     hardware_id: str = "", frame_id: str = "") -> bytes:
    """statuses: (level, name, message, {key: value}) each; values are written as text."""
    w = CdrWriter()
    write_diagnostic_array(w, sec, nsec, statuses, hardware_id, frame_id)
    return w.getvalue()


def write_diagnostic_array(w: CdrWriter, sec: int, nsec: int, statuses, hardware_id: str = "",
                           frame_id: str = "") -> None:
    w.header(sec, nsec, frame_id)
    w.u32(len(statuses))
    for level, name, message, values in statuses:
        w.u8(int(level))
        w.string(name)
        w.string(message)
        w.string(hardware_id)
        w.u32(len(values))
        for k, v in values.items():
            w.string(str(k))
            w.string(_text(v))
