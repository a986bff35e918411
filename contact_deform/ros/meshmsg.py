"""Pre-serialised CDR for the mesh messages: Marker TRIANGLE_LIST, PointCloud2, shape_msgs/Mesh.

rclpy has no fast path for sequences of geometry_msgs/Point (a 20k-point Marker built from
Point objects costs ~0.5 s per frame here), so the vertex data are written with numpy into a
CDR buffer whose fixed parts are built once; ``Publisher.publish(bytes)`` sends it as is and
the MCAP recorder stores the same bytes. test_ros_meshmsg.py checks every byte outside CDR
padding against ``rclpy.serialization.serialize_message`` of the ordinary message.

No rclpy import here: these builders are also used offline (process.py, bench).
"""
from __future__ import annotations

import struct

import numpy as np

from .cdr import CdrReader, CdrWriter

TRIANGLE_LIST = 11
MARKER_ADD = 0
MARKER_DELETEALL = 3
ARROW, CUBE, SPHERE, CYLINDER, SPHERE_LIST = 0, 1, 2, 3, 7
FLOAT32 = 7

IDENTITY_POSE = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)


def stamp_of(t_ns: int) -> tuple[int, int]:
    """(sec, nanosec) of a time in integer nanoseconds."""
    return int(t_ns // 1_000_000_000), int(t_ns % 1_000_000_000)


def write_marker(w: CdrWriter, *, sec: int, nsec: int, frame_id: str, ns: str, id: int,
                 type: int, action: int = MARKER_ADD, pose=IDENTITY_POSE,
                 scale=(1.0, 1.0, 1.0), color=(0.8, 0.8, 0.8, 1.0),
                 points: np.ndarray | None = None, text: str = "") -> None:
    """Append one visualization_msgs/Marker (Jazzy layout) at the writer's position.

    pose: (7,) position xyz then quaternion xyzw; points: (p, 3) float64 in the marker frame.
    """
    _write_until_points(w, sec=sec, nsec=nsec, frame_id=frame_id, ns=ns, id=id, type=type,
                        action=action, pose=pose, scale=scale, color=color)
    pts = np.zeros((0, 3)) if points is None else np.asarray(points, dtype=np.float64)
    w.seq(pts, "<f8", 8)            # geometry_msgs/Point[] points
    _write_after_points(w, text)


def marker_array(markers: list[dict]) -> bytes:
    """CDR of a visualization_msgs/MarkerArray; each dict holds write_marker's arguments."""
    w = CdrWriter()
    w.u32(len(markers))
    for m in markers:
        write_marker(w, **m)
    return w.getvalue()


class _Template:
    """A CDR buffer whose fixed head (stamp patched per frame) and tail are built once.

    The variable block starts 8-aligned relative to the CDR origin, so its float64 view is
    aligned in memory: the buffer is allocated with 4 spare bytes in front.
    """

    def __init__(self, head: bytes, n_var: int, tail: bytes, pad: list[int]) -> None:
        self.head_len = len(head)
        self.n_var = n_var
        self._mem = np.zeros(4 + len(head) + n_var + len(tail), dtype=np.uint8)
        self.buf = self._mem[4:]  # buffer start = CDR origin - 4 (8-aligned + 4)
        self.buf[:len(head)] = np.frombuffer(head, np.uint8)
        self.buf[len(head) + n_var:] = np.frombuffer(tail, np.uint8)
        self.var = self.buf[len(head):len(head) + n_var]
        self.pad = pad  # padding byte positions (for tests)

    def set_stamp(self, sec: int, nsec: int) -> None:
        # std_msgs/Header is the first field: int32 sec at byte 4, uint32 nanosec at 8.
        self.buf[4:12] = np.frombuffer(struct.pack("<iI", sec, nsec), np.uint8)

    def tobytes(self) -> bytes:
        return self.buf.tobytes()


def _split(w_head: CdrWriter, var_bytes: int, build_tail) -> tuple[bytes, bytes, list[int]]:
    head = w_head.getvalue()
    # The tail's alignment depends only on the offset mod 8 after the variable block.
    w_head.buf += b"\x00" * var_bytes
    n_before = len(w_head.buf)
    build_tail(w_head)
    tail = bytes(w_head.buf[n_before:])
    return head, tail, list(w_head.pad)


class TriangleListMarker:
    """visualization_msgs/Marker TRIANGLE_LIST of a fixed-topology deforming surface.

    faces: (f, 3) int vertex indices (outward); each frame writes vertices[faces] (3f points,
    the marker frame = frame_id) straight into the buffer.
    """

    def __init__(self, faces: np.ndarray, frame_id: str, ns: str = "deformed", id: int = 0,
                 color=(0.85, 0.45, 0.35, 1.0)) -> None:
        self.faces_flat = np.ascontiguousarray(np.asarray(faces, dtype=np.int64).ravel())
        n = len(self.faces_flat)
        w = CdrWriter()
        # everything up to the points' length and alignment is fixed; so is the tail
        _write_until_points(w, sec=0, nsec=0, frame_id=frame_id, ns=ns, id=id,
                            type=TRIANGLE_LIST, color=color)
        w.u32(n)
        if n:
            w.align(8)
        head, tail_b, pad = _split(w, 24 * n, _write_after_points)
        self._t = _Template(head, 24 * n, tail_b, pad)
        self._pts = self._t.var.view(np.float64).reshape(n, 3)

    @property
    def pad(self) -> list[int]:
        return self._t.pad

    def serialize(self, vertices: np.ndarray, sec: int, nsec: int) -> bytes:
        """CDR bytes for vertices (k, 3) world [m] at stamp (sec, nsec)."""
        self._t.set_stamp(sec, nsec)
        np.take(np.asarray(vertices, dtype=np.float64), self.faces_flat, axis=0, out=self._pts)
        return self._t.tobytes()


def _write_until_points(w: CdrWriter, *, sec, nsec, frame_id, ns, id, type, color,
                        action=MARKER_ADD, pose=IDENTITY_POSE, scale=(1.0, 1.0, 1.0)) -> None:
    w.header(sec, nsec, frame_id)
    w.string(ns)
    w.i32(id)
    w.i32(type)
    w.i32(action)
    w.f64s(*pose)
    w.f64s(*scale)
    w.f32s(*color)
    w.i32(0)                        # lifetime (builtin_interfaces/Duration): forever
    w.u32(0)
    w.boolean(False)                # frame_locked


def _write_after_points(w: CdrWriter, text: str = "") -> None:
    w.u32(0)                        # std_msgs/ColorRGBA[] colors
    w.string("")                    # texture_resource
    w.header(0, 0, "")              # texture: sensor_msgs/CompressedImage
    w.string("")
    w.u32(0)
    w.u32(0)                        # uv_coordinates
    w.string(text)                  # text
    w.string("")                    # mesh_resource
    w.string("")                    # mesh_file.filename
    w.u32(0)                        # mesh_file.data
    w.boolean(False)                # mesh_use_embedded_materials


class PointCloudXYZ:
    """sensor_msgs/PointCloud2 (height 1, fields x y z float32, dense) of k vertices."""

    def __init__(self, n_points: int, frame_id: str) -> None:
        k = int(n_points)
        w = CdrWriter()
        w.header(0, 0, frame_id)
        w.u32(1)           # height
        w.u32(k)           # width
        w.u32(3)           # fields
        for i, name in enumerate("xyz"):
            w.string(name)
            w.u32(4 * i)
            w.u8(FLOAT32)
            w.u32(1)
        w.boolean(False)   # is_bigendian
        w.u32(12)          # point_step
        w.u32(12 * k)      # row_step
        w.u32(12 * k)      # data length (uint8[], no alignment)
        head, tail, pad = _split(w, 12 * k, lambda wt: wt.boolean(True))  # is_dense
        self.k = k
        self._t = _Template(head, 12 * k, tail, pad)
        # data start is only 4-aligned; float32 needs no more
        self._xyz = self._t.var.view(np.float32).reshape(k, 3)

    @property
    def pad(self) -> list[int]:
        return self._t.pad

    def serialize(self, vertices: np.ndarray, sec: int, nsec: int) -> bytes:
        self._t.set_stamp(sec, nsec)
        self._xyz[...] = vertices  # float64 -> float32 cast in place
        return self._t.tobytes()


def mesh_topology(faces: np.ndarray, vertices: np.ndarray) -> tuple[bytes, list[int]]:
    """CDR of shape_msgs/Mesh: triangles (f, 3) uint32 and vertices (k, 3) [m]; and its padding."""
    w = CdrWriter()
    w.seq(np.asarray(faces).reshape(-1, 3), "<u4", 4)
    w.seq(np.asarray(vertices).reshape(-1, 3), "<f8", 8)
    return w.getvalue(), w.pad


def read_pointcloud_xyz(data: bytes) -> tuple[tuple[int, int, str], np.ndarray]:
    """((sec, nsec, frame_id), xyz (k, 3) float32) from PointCloud2 CDR written by PointCloudXYZ."""
    r = CdrReader(data)
    hdr = r.header()
    height, width = r.u32(), r.u32()
    offsets = {}
    for _ in range(r.u32()):
        name, off, _dt, _c = r.string(), r.u32(), r.u8(), r.u32()
        offsets[name] = off
    r.u8()
    step = r.u32()
    r.u32()
    n = r.u32()
    raw = r.array(n, "u1", 1).reshape(height * width, step)
    xyz = np.stack([raw[:, offsets[c]:offsets[c] + 4].copy().view("<f4")[:, 0] for c in "xyz"], 1)
    return hdr, xyz


def read_marker_points(data: bytes) -> tuple[tuple[int, int, str], np.ndarray]:
    """((sec, nsec, frame_id), points (p, 3)) of a Marker CDR, without building Point objects."""
    r = CdrReader(data)
    hdr = r.header()
    r.string()
    r.i32(), r.i32(), r.i32()
    r.f64s(7), r.f64s(3), r.f32s(4)
    r.i32(), r.u32(), r.u8()
    n = r.u32()
    return hdr, r.array(3 * n, "<f8", 8).reshape(n, 3)


def read_marker_array_poses(data: bytes) -> dict[str, tuple]:
    """ns -> pose (7,) (xyz, quaternion xyzw) of every marker in a MarkerArray CDR.

    Used to see which collider pose a published step used (latency measurement).
    """
    r = CdrReader(data)
    out = {}
    for _ in range(r.u32()):
        r.header()
        ns = r.string()
        r.i32(), r.i32(), r.i32()
        out[ns] = r.f64s(7)
        r.f64s(3), r.f32s(4)
        r.i32(), r.u32(), r.u8()
        r.array(3 * r.u32(), "<f8", 8)       # points
        r.array(4 * r.u32(), "<f4", 4)       # colors
        r.string()                           # texture_resource
        r.header(), r.string(), r.array(r.u32(), "u1", 1)  # texture
        r.array(2 * r.u32(), "<f4", 4)       # uv_coordinates
        r.string(), r.string(), r.string()   # text, mesh_resource, mesh_file.filename
        r.array(r.u32(), "u1", 1)            # mesh_file.data
        r.u8()                               # mesh_use_embedded_materials
    return out
