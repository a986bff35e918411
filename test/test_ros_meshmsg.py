"""Pre-serialised CDR (meshmsg, diagnostics) equals rclpy's serialize_message byte for byte.

Fast-CDR leaves alignment padding uninitialised (stale heap bytes), so the comparison masks
exactly the padding positions our writer recorded -- and those are asserted to be zeros in
ours; every other byte must be identical. Each buffer is also deserialised by rclpy and
compared field by field.
"""
import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from geometry_msgs.msg import Point  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from sensor_msgs.msg import PointCloud2, PointField  # noqa: E402
from shape_msgs.msg import Mesh, MeshTriangle  # noqa: E402
from visualization_msgs.msg import Marker, MarkerArray  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402

from contact_deform.ros import meshmsg  # noqa: E402
from contact_deform.ros.cdr import CdrError, CdrReader, CdrWriter  # noqa: E402
from contact_deform.ros.diagnostics import diagnostic_array, write_diagnostic_array  # noqa: E402


def assert_same_cdr(ours: bytes, ref: bytes, pad: list[int]) -> None:
    a = np.frombuffer(ours, np.uint8).copy()
    b = np.frombuffer(ref, np.uint8).copy()
    assert len(a) == len(b), f"length: ours {len(a)}, rclpy {len(b)}"
    assert np.all(a[pad] == 0), "our padding must be zeros"
    a[pad] = 0
    b[pad] = 0
    diff = np.nonzero(a != b)[0]
    assert diff.size == 0, f"bytes differ at {diff[:10]} (of {len(a)})"


def _points(V):
    return [Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in V]


SIZES = [(1, 1), (3, 1), (5, 3), (7, 9), (64, 33), (301, 97)]  # (vertices, faces), odd counts


@pytest.mark.parametrize("k,f", SIZES)
@pytest.mark.parametrize("frame_id", ["world", "w", "abc"])  # string lengths shift alignment
def test_triangle_marker_equals_serialize_message(k, f, frame_id):
    rng = np.random.default_rng(k * 31 + f)
    V = rng.normal(size=(k, 3))
    F = rng.integers(0, k, size=(f, 3))
    b = meshmsg.TriangleListMarker(F, frame_id, ns="deformed", id=3, color=(0.1, 0.2, 0.3, 1.0))
    ours = b.serialize(V, 1234, 567890)
    m = Marker()
    m.header.frame_id = frame_id
    m.header.stamp.sec, m.header.stamp.nanosec = 1234, 567890
    m.ns, m.id, m.type, m.action = "deformed", 3, Marker.TRIANGLE_LIST, Marker.ADD
    m.pose.orientation.w = 1.0
    m.scale.x = m.scale.y = m.scale.z = 1.0
    m.color.r, m.color.g, m.color.b, m.color.a = 0.1, 0.2, 0.3, 1.0
    m.points = _points(V[F.ravel()])
    assert_same_cdr(ours, serialize_message(m), b.pad)
    back = deserialize_message(ours, Marker)
    P = np.array([[p.x, p.y, p.z] for p in back.points])
    np.testing.assert_array_equal(P, V[F.ravel()])
    assert back.header.frame_id == frame_id and back.header.stamp.nanosec == 567890
    # the buffer is reused: a second frame must not leak the first
    ours2 = b.serialize(V + 1.0, 1235, 0)
    hdr, P2 = meshmsg.read_marker_points(ours2)
    assert hdr == (1235, 0, frame_id)
    np.testing.assert_array_equal(P2, V[F.ravel()] + 1.0)


@pytest.mark.parametrize("k", [1, 2, 5, 7, 1000, 1001])
def test_pointcloud_equals_serialize_message(k):
    V = np.random.default_rng(k).normal(size=(k, 3))
    b = meshmsg.PointCloudXYZ(k, "world")
    ours = b.serialize(V, 7, 8)
    msg = PointCloud2()
    msg.header.frame_id = "world"
    msg.header.stamp.sec, msg.header.stamp.nanosec = 7, 8
    msg.height, msg.width = 1, k
    msg.fields = [PointField(name=c, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                  for i, c in enumerate("xyz")]
    msg.point_step, msg.row_step = 12, 12 * k
    msg.data = V.astype(np.float32).tobytes()
    msg.is_dense = True
    assert_same_cdr(ours, serialize_message(msg), b.pad)
    hdr, xyz = meshmsg.read_pointcloud_xyz(ours)
    assert hdr == (7, 8, "world")
    np.testing.assert_array_equal(xyz, V.astype(np.float32))


@pytest.mark.parametrize("k,f", SIZES)
def test_mesh_topology_equals_serialize_message(k, f):
    rng = np.random.default_rng(f)
    V = rng.normal(size=(k, 3))
    F = rng.integers(0, k, size=(f, 3))
    ours, pad = meshmsg.mesh_topology(F, V)
    msg = Mesh(triangles=[MeshTriangle(vertex_indices=[int(i) for i in t]) for t in F],
               vertices=_points(V))
    assert_same_cdr(ours, serialize_message(msg), pad)
    back = deserialize_message(ours, Mesh)
    np.testing.assert_array_equal([t.vertex_indices for t in back.triangles], F)


def test_marker_array_equals_serialize_message():
    pts = np.random.default_rng(1).normal(size=(5, 3))
    specs = [dict(sec=1, nsec=2, frame_id="world", ns="collider/cube", id=0,
                  type=meshmsg.TRIANGLE_LIST, pose=(0.1, 0.2, 0.3, 0.0, 0.0, 0.6, 0.8),
                  color=(0.3, 0.5, 0.9, 0.5), points=pts[:3]),
             dict(sec=1, nsec=2, frame_id="world", ns="contact_points/cube", id=0,
                  type=meshmsg.SPHERE_LIST, scale=(0.002, 0.002, 0.002), points=pts),
             dict(sec=1, nsec=2, frame_id="world", ns="contact_force/cube", id=0,
                  type=meshmsg.ARROW, action=2, text="x")]
    w = CdrWriter()
    w.u32(len(specs))
    for s in specs:
        meshmsg.write_marker(w, **s)
    ours = w.getvalue()
    assert ours == meshmsg.marker_array(specs)
    ref = MarkerArray()
    for s in specs:
        m = Marker()
        m.header.frame_id = s["frame_id"]
        m.header.stamp.sec, m.header.stamp.nanosec = s["sec"], s["nsec"]
        m.ns, m.id, m.type, m.action = s["ns"], s["id"], s["type"], s.get("action", 0)
        p = s.get("pose", meshmsg.IDENTITY_POSE)
        m.pose.position.x, m.pose.position.y, m.pose.position.z = p[:3]
        (m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z,
         m.pose.orientation.w) = p[3:]
        m.scale.x, m.scale.y, m.scale.z = s.get("scale", (1.0, 1.0, 1.0))
        m.color.r, m.color.g, m.color.b, m.color.a = s.get("color", (0.8, 0.8, 0.8, 1.0))
        m.points = _points(s["points"]) if s.get("points") is not None else []
        m.text = s.get("text", "")
        ref.markers.append(m)
    assert_same_cdr(ours, serialize_message(ref), w.pad)


def test_diagnostic_array_equals_serialize_message():
    statuses = [(0, "contact_deform: simulation", "ok", {"steps": 12, "rate": "89.90"}),
                (1, "contact_deform: inputs", "stale: cube", {"stale": "cube", "flag": True}),
                (2, "x", "", {})]
    ours = diagnostic_array(5, 6, statuses, hardware_id="scene hand")
    w = CdrWriter()
    write_diagnostic_array(w, 5, 6, statuses, hardware_id="scene hand")
    assert w.getvalue() == ours
    ref = DiagnosticArray()
    ref.header.stamp.sec, ref.header.stamp.nanosec = 5, 6
    for level, name, msg, vals in statuses:
        ref.status.append(DiagnosticStatus(
            level=bytes([level]), name=name, message=msg, hardware_id="scene hand",
            values=[KeyValue(key=k, value=("true" if v is True else str(v)))
                    for k, v in vals.items()]))
    assert_same_cdr(ours, serialize_message(ref), w.pad)
    back = deserialize_message(ours, DiagnosticArray)
    assert [s.name for s in back.status] == [s[1] for s in statuses]
    assert back.status[1].values[1].value == "true" and back.status[0].values[0].value == "12"


def test_reader_rejects_truncated_and_foreign_buffers():
    b = meshmsg.PointCloudXYZ(10, "world").serialize(np.zeros((10, 3)), 0, 0)
    with pytest.raises(CdrError, match="too short"):
        meshmsg.read_pointcloud_xyz(b[:40])
    with pytest.raises(CdrError, match="encapsulation"):
        CdrReader(b"\x01\x00\x00\x00" + b[4:])


def test_read_marker_array_poses():
    specs = [dict(sec=1, nsec=2, frame_id="world", ns=f"collider/{n}", id=i,
                  type=meshmsg.TRIANGLE_LIST, pose=(0.1 * i, 0.2, 0.3, 0.0, 0.0, 0.6, 0.8),
                  points=np.zeros((3 * i + 1, 3)), text="t" * i)
             for i, n in enumerate(["cube", "sphere", "x"])]
    poses = meshmsg.read_marker_array_poses(meshmsg.marker_array(specs))
    assert poses == {s["ns"]: s["pose"] for s in specs}
