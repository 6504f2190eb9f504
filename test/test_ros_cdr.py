# SPDX-License-Identifier: Apache-2.0
"""The numpy CDR encoder gives the bytes of `rclpy.serialization.serialize_message`.

rmw_fastrtps leaves alignment padding uninitialised, so the comparison masks the padding
ranges the encoder reports; deserialising the encoder's bytes back to the original message
checks independently that the padding sits where a CDR reader expects it.
"""

import itertools

from geometry_msgs.msg import Point
from nav_msgs.msg import OccupancyGrid
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from grass_sim.io import cdr


def _to_ros_marker(spec: cdr.MarkerSpec) -> Marker:
    """Build the rclpy Marker that `spec` describes, the slow per-point way."""
    m = Marker()
    m.header.stamp.sec = spec.header.sec
    m.header.stamp.nanosec = spec.header.nanosec
    m.header.frame_id = spec.header.frame_id
    m.ns, m.id, m.type, m.action = spec.ns, spec.id, spec.type, spec.action
    p, q = spec.pose.position, spec.pose.orientation
    m.pose.position.x, m.pose.position.y, m.pose.position.z = map(float, p)
    (m.pose.orientation.x, m.pose.orientation.y,
     m.pose.orientation.z, m.pose.orientation.w) = map(float, q)
    m.scale.x, m.scale.y, m.scale.z = map(float, spec.scale)
    m.color = ColorRGBA(r=float(spec.color[0]), g=float(spec.color[1]),
                        b=float(spec.color[2]), a=float(spec.color[3]))
    m.lifetime.sec, m.lifetime.nanosec = spec.lifetime
    m.frame_locked = bool(spec.frame_locked)
    m.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in spec.points]
    if spec.colors is not None:
        m.colors = [ColorRGBA(r=float(r), g=float(g), b=float(b), a=float(a))
                    for r, g, b, a in spec.colors]
    m.text = spec.text
    m.mesh_resource = spec.mesh_resource
    return m


def _assert_same_message(ours: bytes, reference, padding: list[tuple[int, int]]) -> None:
    """Compare with `serialize_message(reference)`: bytes with padding masked, and decoded."""
    expected = bytes(serialize_message(reference))
    _assert_same_bytes(ours, expected, padding)
    # float32 fields of `reference` hold Python doubles, so compare decoded with decoded.
    assert deserialize_message(ours, type(reference)) == deserialize_message(
        expected, type(reference))


def _assert_same_bytes(ours: bytes, reference: bytes, padding: list[tuple[int, int]]) -> None:
    assert len(ours) == len(reference)
    mine, theirs = bytearray(ours), bytearray(reference)
    for start, stop in padding:
        assert mine[start:stop] == bytes(stop - start)    # our padding is zero
        theirs[start:stop] = bytes(stop - start)
    assert mine == theirs


def _random_spec(rng: np.random.Generator, *, frame_id: str, ns: str, count: int,
                 with_colors: bool, text: str, marker_id: int = 3) -> cdr.MarkerSpec:
    return cdr.MarkerSpec(
        header=cdr.HeaderSpec(1_700_000_000 + count, 123_456_789, frame_id),
        ns=ns, id=marker_id, type=cdr.TRIANGLE_LIST if count % 3 == 0 else cdr.LINE_LIST,
        action=cdr.ADD,
        pose=cdr.PoseSpec((1.5, -2.0, 0.25), (0.0, 0.0, 0.38268343, 0.92387953)),
        scale=(0.01, 1.0, 2.0), color=(0.1, 0.2, 0.3, 0.4), lifetime=(1, 500_000_000),
        frame_locked=bool(count % 2), points=rng.normal(size=(count, 3)),
        colors=rng.random((count, 4), dtype=np.float32) if with_colors else None, text=text)


STRINGS = ['', 'a', 'ab', 'abc', 'map', 'blades', 'billboard', 'grünes Gras']


@pytest.mark.parametrize('frame_id,ns', list(itertools.product(STRINGS[:6], STRINGS)))
def test_marker_bytes_match_for_strings_shifting_alignment(frame_id: str, ns: str) -> None:
    rng = np.random.default_rng(len(frame_id) * 17 + len(ns))
    for count, with_colors, text in itertools.product([0, 1, 2, 3], [False, True], STRINGS[:4]):
        spec = _random_spec(rng, frame_id=frame_id, ns=ns, count=count,
                            with_colors=with_colors, text=text)
        padding: list[tuple[int, int]] = []
        ours = cdr.encode_marker(spec, padding=padding)
        reference = _to_ros_marker(spec)
        _assert_same_message(ours, reference, padding)


@pytest.mark.parametrize('count', [0, 1, 2, 5, 6, 7, 64, 1001])
def test_marker_array_bytes_match_for_several_markers(count: int) -> None:
    rng = np.random.default_rng(count)
    specs = [cdr.MarkerSpec(header=cdr.HeaderSpec(10, 20, 'map'), ns='blades',
                            action=cdr.DELETEALL)]
    for i, ns in enumerate(['blades', 'billboards', 'ground', 'vehicles']):
        specs.append(_random_spec(rng, frame_id='map', ns=ns, count=count + i,
                                  with_colors=bool(i % 2), text='x' * i, marker_id=i))
    padding: list[tuple[int, int]] = []
    ours = cdr.encode_marker_array(specs, padding=padding)
    reference = MarkerArray(markers=[_to_ros_marker(s) for s in specs])
    _assert_same_message(ours, reference, padding)


@pytest.mark.parametrize('frame_id', STRINGS[:5])
def test_fast_marker_array_path_matches_serialize_message(frame_id: str) -> None:
    # Without `padding` the markers are written in cached chunks: the same bytes, checked
    # against rclpy with the padding (where the reference leaves bytes undefined) masked.
    rng = np.random.default_rng(len(frame_id))
    specs = []
    for i, (ns, mesh) in enumerate(itertools.product(STRINGS, ['', 'file:///tmp/a.stl'])):
        spec = _random_spec(rng, frame_id=frame_id, ns=ns, count=i % 5,
                            with_colors=bool(i % 3 == 0), text='t' * (i % 4), marker_id=i)
        spec.mesh_resource = mesh
        specs.append(spec)
    padding: list[tuple[int, int]] = []
    slow = cdr.encode_marker_array(specs, padding=padding)
    fast = cdr.encode_marker_array(specs)
    reference = MarkerArray(markers=[_to_ros_marker(s) for s in specs])
    _assert_same_message(fast, reference, padding)
    assert fast == slow
    assert all(cdr.encode_marker(s) == cdr.encode_marker(s, padding=[]) for s in specs)


def test_empty_marker_array_and_default_marker() -> None:
    assert cdr.encode_marker_array([]) == bytes(serialize_message(MarkerArray()))
    padding: list[tuple[int, int]] = []
    ours = cdr.encode_marker(cdr.MarkerSpec(scale=(0.0, 0.0, 0.0), color=(0.0, 0.0, 0.0, 0.0),
                                            type=0), padding=padding)
    _assert_same_message(ours, Marker(), padding)


def test_colors_empty_array_equals_none() -> None:
    points = np.ones((4, 3))
    a = cdr.encode_marker(cdr.MarkerSpec(points=points, colors=None))
    b = cdr.encode_marker(cdr.MarkerSpec(points=points, colors=np.zeros((0, 4))))
    assert a == b


def test_float32_points_are_widened_exactly() -> None:
    points = np.random.default_rng(1).normal(size=(9, 3)).astype(np.float32)
    spec = cdr.MarkerSpec(points=points, colors=np.full((9, 4), 0.5, dtype=np.float64))
    msg = deserialize_message(cdr.encode_marker(spec), Marker)
    got = np.array([[p.x, p.y, p.z] for p in msg.points])
    assert np.array_equal(got, points.astype(np.float64))


@pytest.mark.parametrize('points,colors', [
    (np.zeros((4, 2)), None),
    (np.zeros((4, 3)), np.zeros((3, 4))),
    (np.zeros((4, 3)), np.zeros((4, 3))),
])
def test_bad_shapes_raise(points: np.ndarray, colors: np.ndarray | None) -> None:
    with pytest.raises(ValueError):
        cdr.encode_marker(cdr.MarkerSpec(points=points, colors=colors))


def _to_ros_grid(header: cdr.HeaderSpec, data: np.ndarray, resolution: float,
                 origin: cdr.PoseSpec, load: tuple[int, int]) -> OccupancyGrid:
    g = OccupancyGrid()
    g.header.stamp.sec, g.header.stamp.nanosec = header.sec, header.nanosec
    g.header.frame_id = header.frame_id
    g.info.map_load_time.sec, g.info.map_load_time.nanosec = load
    g.info.resolution = resolution
    g.info.height, g.info.width = data.shape
    g.info.origin.position.x, g.info.origin.position.y, g.info.origin.position.z = origin.position
    (g.info.origin.orientation.x, g.info.origin.orientation.y,
     g.info.origin.orientation.z, g.info.origin.orientation.w) = origin.orientation
    g.data = data.reshape(-1).tolist()
    return g


@pytest.mark.parametrize('shape', [(0, 0), (1, 1), (1, 7), (3, 5), (48, 48), (127, 33)])
@pytest.mark.parametrize('frame_id', ['', 'm', 'map', 'odom_x'])
def test_occupancy_grid_bytes_match(shape: tuple[int, int], frame_id: str) -> None:
    rng = np.random.default_rng(shape[0] * 31 + shape[1])
    data = rng.integers(-1, 101, size=shape, dtype=np.int8)
    header = cdr.HeaderSpec(42, 999_999_999, frame_id)
    origin = cdr.PoseSpec((-6.0, -6.5, 0.0), (0.0, 0.0, 0.0, 1.0))
    padding: list[tuple[int, int]] = []
    ours = cdr.encode_occupancy_grid(header, data, resolution=0.25, origin=origin,
                                     map_load_time=(3, 4), padding=padding)
    reference = _to_ros_grid(header, data, 0.25, origin, (3, 4))
    _assert_same_message(ours, reference, padding)


def test_occupancy_grid_rows_are_y() -> None:
    data = np.arange(6, dtype=np.int8).reshape(2, 3)          # 2 rows (y), 3 columns (x)
    msg = deserialize_message(
        cdr.encode_occupancy_grid(cdr.HeaderSpec(), data, resolution=1.0), OccupancyGrid)
    assert (msg.info.width, msg.info.height) == (3, 2)
    assert list(msg.data) == [0, 1, 2, 3, 4, 5]


def test_large_line_list_round_trips() -> None:
    """100,000 segments (200,000 points with colours) decode back to the same arrays."""
    rng = np.random.default_rng(5)
    points = rng.normal(size=(200_000, 3)).astype(np.float32)
    colors = rng.random((200_000, 4), dtype=np.float32)
    data = cdr.encode_marker_array([
        cdr.MarkerSpec(header=cdr.HeaderSpec(0, 0, 'map'), action=cdr.DELETEALL),
        cdr.MarkerSpec(header=cdr.HeaderSpec(0, 0, 'map'), ns='blades', points=points,
                       colors=colors, scale=(0.005, 0.0, 0.0))])
    msg = deserialize_message(data, MarkerArray)
    assert len(msg.markers) == 2
    assert len(msg.markers[1].points) == 200_000
    assert msg.markers[1].points[-1].x == pytest.approx(float(points[-1, 0]))
    assert msg.markers[1].colors[12345].a == pytest.approx(float(colors[12345, 3]))
