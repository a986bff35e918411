"""Input messages at the boundary: CDR parsing and validation, no rclpy.

The node subscribes raw (the CDR bytes are recorded as received and parsed here without
building Python messages); process.py reads the same bytes from a bag. Every check says
what was expected and what arrived; the caller counts and logs (throttled) the rejections.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cdr import CdrError, CdrReader


class InputRejected(Exception):
    """A message failed validation. ``kind`` names the diagnostics counter."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


@dataclass
class PoseInput:
    stamp_ns: int
    frame_id: str
    position: np.ndarray     # (3,) [m], frame_id
    quat: np.ndarray         # (4,) x y z w (as received)


@dataclass
class JointInput:
    stamp_ns: int
    names: list[str]
    positions: np.ndarray    # (j,) [rad]


def parse_pose_stamped(data: bytes) -> PoseInput:
    """geometry_msgs/PoseStamped CDR -> PoseInput (InputRejected 'malformed' if it is not one)."""
    try:
        r = CdrReader(data)
        sec, nsec, frame = r.header()
        v = np.array(r.f64s(7))
    except (CdrError, UnicodeDecodeError) as e:
        raise InputRejected("malformed", f"expected a geometry_msgs/PoseStamped, {e}") from e
    return PoseInput(sec * 1_000_000_000 + nsec, frame, v[:3], v[3:])


def parse_joint_state(data: bytes) -> JointInput:
    """sensor_msgs/JointState CDR -> JointInput (positions only; velocity/effort ignored)."""
    try:
        r = CdrReader(data)
        sec, nsec, _frame = r.header()
        n = r.u32()
        if n > 100_000:
            raise CdrError(f"{n} joint names is implausible")
        names = [r.string() for _ in range(n)]
        m = r.u32()
        pos = r.array(m, "<f8", 8).astype(np.float64)
    except (CdrError, UnicodeDecodeError) as e:
        raise InputRejected("malformed", f"expected a sensor_msgs/JointState, {e}") from e
    return JointInput(sec * 1_000_000_000 + nsec, names, pos)


def check_stamp(stamp_ns: int, now_ns: int, last_ns: int | None, max_future_ns: int) -> None:
    """Reject stamps far in the future or going backwards (a zero stamp means 'now')."""
    if stamp_ns == 0:
        return
    if stamp_ns - now_ns > max_future_ns:
        raise InputRejected("future_stamp", f"stamp {stamp_ns * 1e-9:.6f} s is "
                            f"{(stamp_ns - now_ns) * 1e-9:.3f} s ahead of the clock "
                            f"(at most {max_future_ns * 1e-9:.3f} s expected)")
    if last_ns is not None and stamp_ns < last_ns:
        raise InputRejected("stamp_backwards", f"stamp {stamp_ns * 1e-9:.6f} s is earlier than "
                            f"the previous {last_ns * 1e-9:.6f} s")


def validate_pose(p: PoseInput, frame_id: str, quat_tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,), unit quaternion (4,) xyzw) of a valid pose in ``frame_id``.

    A quaternion with |‖q‖ - 1| <= quat_tolerance is normalised; others (and zero-length
    ones) are rejected, as are non-finite values and other frames.
    """
    if p.frame_id != frame_id:
        raise InputRejected("wrong_frame", f"pose in frame {p.frame_id!r}, expected the world "
                            f"frame {frame_id!r} (no TF lookup is done)")
    if not (np.all(np.isfinite(p.position)) and np.all(np.isfinite(p.quat))):
        raise InputRejected("non_finite", f"pose has non-finite values: position "
                            f"{p.position.tolist()}, orientation {p.quat.tolist()}")
    if np.max(np.abs(p.quat)) > 1e3:  # far from unit; also keeps the norm from overflowing
        raise InputRejected("bad_quaternion", f"orientation {p.quat.tolist()} is not a unit "
                            f"quaternion")
    n = float(np.linalg.norm(p.quat))
    if abs(n - 1.0) > quat_tolerance:
        raise InputRejected("bad_quaternion", f"orientation norm {n:.6g}, expected 1 "
                            f"(within {quat_tolerance:g}; normalised inside that)")
    return p.position.astype(np.float64), p.quat / n


def validate_joints(j: JointInput, known: set[str]) -> tuple[dict[str, float], list[str]]:
    """(name -> position for known joints, unknown names) of a JointState."""
    if len(j.names) == 0 and len(j.positions) == 0:
        raise InputRejected("empty", "JointState has no names and no positions")
    if len(j.names) != len(j.positions):
        raise InputRejected("length_mismatch", f"JointState has {len(j.names)} names and "
                            f"{len(j.positions)} positions (expected equal lengths)")
    if not np.all(np.isfinite(j.positions)):
        bad = [n for n, v in zip(j.names, j.positions) if not np.isfinite(v)]
        raise InputRejected("non_finite", f"JointState has non-finite positions for {bad}")
    targets = {n: float(v) for n, v in zip(j.names, j.positions) if n in known}
    unknown = [n for n in j.names if n not in known]
    return targets, unknown
