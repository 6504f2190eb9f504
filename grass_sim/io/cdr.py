# SPDX-License-Identifier: Apache-2.0
"""CDR bytes of large messages built with numpy instead of per-point Python objects.

Building a `visualization_msgs/MarkerArray` with 200,000 `geometry_msgs/Point` objects costs
about half a second in rclpy; here the point and colour arrays go into the CDR stream as
single numpy buffers, so the same message takes a few milliseconds. The bytes are exactly what
`rclpy.serialization.serialize_message` gives for the equivalent message (the tests check
this), and `Publisher.publish(bytes)` sends them raw.

Layout (plain CDR / XCDR1, little endian, as rmw_fastrtps writes it):

* a 4-byte encapsulation header `00 01 00 00` (CDR_LE, no options);
* every primitive aligned to its own size (doubles to 8), offsets counted from the end of the
  encapsulation header;
* a string is a uint32 length that counts the terminating NUL, the UTF-8 bytes, then NUL;
* a sequence is a uint32 element count followed by the elements; an empty sequence adds no
  alignment padding after the count;
* no padding after the last member.

Padding bytes are zero here, while rmw_fastrtps leaves them uninitialised, so two encodings
of one message can differ in their padding only. Pass a list as `padding` to learn where the
padding is, e.g. to compare with `serialize_message` output with those bytes masked.

This module imports neither rclpy nor message packages.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import functools
import struct
from typing import Sequence

import numpy as np

ENCAPSULATION_CDR_LE = b'\x00\x01\x00\x00'
"""The encapsulation header of little-endian plain CDR."""

# visualization_msgs/Marker type and action constants.
ARROW = 0
CUBE = 1
SPHERE = 2
CYLINDER = 3
LINE_STRIP = 4
LINE_LIST = 5
CUBE_LIST = 6
SPHERE_LIST = 7
POINTS = 8
TEXT_VIEW_FACING = 9
MESH_RESOURCE = 10
TRIANGLE_LIST = 11
ADD = 0
MODIFY = 0
DELETE = 2
DELETEALL = 3

_EMPTY_POINTS = np.zeros((0, 3), dtype=np.float64)


@dataclass(frozen=True)
class HeaderSpec:
    """The fields of a `std_msgs/Header`."""

    sec: int = 0
    """Stamp seconds (int32) [s]."""
    nanosec: int = 0
    """Stamp nanoseconds (uint32, < 1e9) [ns]."""
    frame_id: str = ''
    """Frame of the message's data."""

    @classmethod
    def from_nanoseconds(cls, stamp_ns: int, frame_id: str) -> 'HeaderSpec':
        """Return a header for a time in integer nanoseconds [ns] and a frame."""
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        return cls(sec, nanosec, frame_id)


@dataclass(frozen=True)
class PoseSpec:
    """The fields of a `geometry_msgs/Pose`; the default is the identity."""

    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Position (x, y, z) [m]."""
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    """Orientation quaternion (x, y, z, w)."""


@dataclass
class MarkerSpec:
    """The fields of a `visualization_msgs/Marker` that grass_sim fills.

    The texture, UV and mesh-file fields are always empty and `mesh_use_embedded_materials` is
    false.
    """

    header: HeaderSpec = field(default_factory=HeaderSpec)
    """Stamp and frame of the marker."""
    ns: str = ''
    """Namespace; (ns, id) identifies a marker."""
    id: int = 0  # noqa: A003 (the message's field name)
    """Marker id within the namespace (int32)."""
    type: int = LINE_LIST  # noqa: A003 (the message's field name)
    """Marker type, e.g. `LINE_LIST` or `TRIANGLE_LIST`."""
    action: int = ADD
    """`ADD`, `DELETE` or `DELETEALL`."""
    pose: PoseSpec = field(default_factory=PoseSpec)
    """Pose of the marker in `header.frame_id`; points are given in this pose's frame."""
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Scale; for LINE_LIST only x is used (line width [m])."""
    color: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    """Colour (r, g, b, a) in 0..1, used when `colors` is empty."""
    lifetime: tuple[int, int] = (0, 0)
    """Lifetime (sec, nanosec); zero means forever."""
    frame_locked: bool = False
    """Whether the marker follows its frame."""
    points: np.ndarray = field(default_factory=lambda: _EMPTY_POINTS)
    """Vertices, shape (N, 3), any float dtype [m]; sent as float64."""
    colors: np.ndarray | None = None
    """Per-vertex colours (r, g, b, a), shape (N, 4), any float dtype; sent as float32."""
    text: str = ''
    """Text of a TEXT_VIEW_FACING marker."""
    mesh_resource: str = ''
    """Mesh URI of a MESH_RESOURCE marker."""


class _CdrWriter:
    """Collects CDR chunks and keeps the offset that alignment is computed from."""

    def __init__(self, padding: list[tuple[int, int]] | None = None) -> None:
        self._chunks: list = [ENCAPSULATION_CDR_LE]
        self._offset = 0
        self._padding = padding

    def align(self, size: int) -> None:
        """Pad with zeros so that the next value starts at a multiple of `size`."""
        pad = -self._offset % size
        if pad:
            self._chunks.append(b'\x00' * pad)
            if self._padding is not None:
                start = len(ENCAPSULATION_CDR_LE) + self._offset
                self._padding.append((start, start + pad))
            self._offset += pad

    def raw(self, data) -> None:
        """Append a bytes-like object (bytes or a C-contiguous numpy array) as it is."""
        self._chunks.append(data)
        self._offset += memoryview(data).nbytes

    def pack(self, fmt: str, alignment: int, *values) -> None:
        """Append little-endian `values` packed by struct format `fmt`, aligned first."""
        self.align(alignment)
        self.raw(struct.pack('<' + fmt, *values))

    def string(self, text: str) -> None:
        """Append a CDR string: uint32 length with NUL, UTF-8 bytes, NUL."""
        data = text.encode('utf-8') + b'\x00'
        self.pack('I', 4, len(data))
        self.raw(data)

    def sequence(self, array: np.ndarray, count: int, alignment: int) -> None:
        """Append a sequence of `count` elements whose bytes are `array`."""
        self.pack('I', 4, count)
        if count:
            self.align(alignment)
            self.raw(array)

    def header(self, header: HeaderSpec) -> None:
        """Append a std_msgs/Header."""
        self.pack('iI', 4, header.sec, header.nanosec)
        self.string(header.frame_id)

    def pose(self, pose: PoseSpec) -> None:
        """Append a geometry_msgs/Pose (7 doubles)."""
        self.pack('7d', 8, *pose.position, *pose.orientation)

    def getvalue(self) -> bytes:
        """Return the whole message, encapsulation header included."""
        return b''.join(self._chunks)


def _points_buffer(points: np.ndarray) -> np.ndarray:
    array = np.ascontiguousarray(points, dtype='<f8')
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f'marker points must have shape (N, 3), got {array.shape}')
    return array


def _colors_buffer(colors: np.ndarray | None, count: int) -> np.ndarray:
    if colors is None:
        return np.zeros((0, 4), dtype='<f4')
    array = np.ascontiguousarray(colors, dtype='<f4')
    if array.ndim != 2 or array.shape[1] != 4:
        raise ValueError(f'marker colors must have shape (N, 4), got {array.shape}')
    if len(array) not in (0, count):
        raise ValueError(
            f'marker colors must be empty or one per point: {len(array)} for {count} points')
    return array


def _cdr_string(text: str) -> bytes:
    """A CDR string from a 4-aligned offset, padded with zeros to a multiple of 4."""
    data = text.encode('utf-8') + b'\x00'
    out = struct.pack('<I', len(data)) + data
    return out + b'\x00' * (-len(out) % 4)


@functools.lru_cache(maxsize=256)
def _marker_names(frame_id: str, ns: str) -> bytes:
    """Header frame_id and ns strings of a marker, each padded for the next 4-aligned field."""
    return _cdr_string(frame_id) + _cdr_string(ns)


@functools.lru_cache(maxsize=64)
def _marker_tail(text: str, mesh_resource: str) -> bytes:
    """Everything after a marker's colours (from a 4-aligned offset): texture_resource, an
    empty texture, no uv_coordinates, text, mesh_resource, an empty mesh_file, False."""
    empty = _cdr_string('')
    return (empty + struct.pack('<iI', 0, 0) + empty + empty + struct.pack('<II', 0, 0)
            + _cdr_string(text) + _cdr_string(mesh_resource) + empty
            + struct.pack('<I?', 0, False))


_MARKER_FIELDS = struct.Struct('<7d3d4fiI?')


def _write_marker_fast(writer: _CdrWriter, marker: MarkerSpec, points: np.ndarray,
                       colors: np.ndarray) -> None:
    """`_write_marker` in a few chunks: the strings and the constant tail are cached and the
    fixed fields packed at once (the same bytes; no padding ranges recorded)."""
    writer.align(4)
    h = marker.header
    names = _marker_names(h.frame_id, marker.ns)
    chunks = writer._chunks    # noqa: SLF001 - the writer's own buffer
    chunks.append(struct.pack('<iI', h.sec, h.nanosec))
    chunks.append(names)
    chunks.append(struct.pack('<iii', marker.id, marker.type, marker.action))
    offset = writer._offset + 8 + len(names) + 12    # noqa: SLF001
    if offset % 8:
        chunks.append(b'\x00' * 4)
        offset += 4
    chunks.append(_MARKER_FIELDS.pack(*marker.pose.position, *marker.pose.orientation,
                                      *marker.scale, *marker.color, *marker.lifetime,
                                      bool(marker.frame_locked)))
    writer._offset = offset + _MARKER_FIELDS.size    # noqa: SLF001
    writer.sequence(points, len(points), 8)
    writer.sequence(colors, len(colors), 4)
    tail = _marker_tail(marker.text, marker.mesh_resource)
    writer.align(4)
    writer.raw(tail)


def _write_marker(writer: _CdrWriter, marker: MarkerSpec) -> None:
    points = _points_buffer(marker.points)
    colors = _colors_buffer(marker.colors, len(points))
    if writer._padding is None:    # noqa: SLF001
        _write_marker_fast(writer, marker, points, colors)
        return
    writer.header(marker.header)
    writer.string(marker.ns)
    writer.pack('iii', 4, marker.id, marker.type, marker.action)
    writer.pose(marker.pose)
    writer.pack('3d', 8, *marker.scale)
    writer.pack('4f', 4, *marker.color)
    writer.pack('iI?', 4, *marker.lifetime, bool(marker.frame_locked))
    writer.sequence(points, len(points), 8)
    writer.sequence(colors, len(colors), 4)
    writer.string('')                      # texture_resource
    writer.header(HeaderSpec())            # texture: sensor_msgs/CompressedImage
    writer.string('')                      # texture.format
    writer.pack('I', 4, 0)                 # texture.data (uint8[])
    writer.pack('I', 4, 0)                 # uv_coordinates
    writer.string(marker.text)
    writer.string(marker.mesh_resource)
    writer.string('')                      # mesh_file.filename
    writer.pack('I', 4, 0)                 # mesh_file.data (uint8[])
    writer.pack('?', 1, False)             # mesh_use_embedded_materials


def encode_marker(marker: MarkerSpec, *, padding: list[tuple[int, int]] | None = None) -> bytes:
    """Return the CDR bytes of one `visualization_msgs/Marker`.

    Args:
        marker: The marker's fields.
        padding: If given, the (start, stop) byte ranges of alignment padding are appended.

    Returns:
        Bytes equal to `serialize_message` of the equivalent `Marker`.

    Raises:
        ValueError: `points` is not (N, 3), or `colors` is neither empty nor (N, 4).
    """
    writer = _CdrWriter(padding)
    _write_marker(writer, marker)
    return writer.getvalue()


def encode_marker_array(markers: Sequence[MarkerSpec], *,
                        padding: list[tuple[int, int]] | None = None) -> bytes:
    """Return the CDR bytes of a `visualization_msgs/MarkerArray`.

    Args:
        markers: The markers in order (a DELETEALL first clears what was shown before).
        padding: If given, the (start, stop) byte ranges of alignment padding are appended.

    Returns:
        Bytes equal to `serialize_message` of the equivalent `MarkerArray`, ready for
        `Publisher.publish(bytes)`.

    Raises:
        ValueError: A marker's `points` is not (N, 3) or its `colors` is neither empty nor
            (N, 4).
    """
    writer = _CdrWriter(padding)
    writer.pack('I', 4, len(markers))
    for marker in markers:
        _write_marker(writer, marker)
    return writer.getvalue()


def encode_occupancy_grid(header: HeaderSpec, data: np.ndarray, *, resolution: float,
                          origin: PoseSpec | None = None,
                          map_load_time: tuple[int, int] = (0, 0),
                          padding: list[tuple[int, int]] | None = None) -> bytes:
    """Return the CDR bytes of a `nav_msgs/OccupancyGrid`.

    Args:
        header: Stamp and frame of the grid.
        data: Cell values, shape (height, width), row index = y, int8 (0..100, -1 unknown);
            sent row-major, so cell (row, col) is `data[row * width + col]`.
        resolution: Cell edge [m/cell].
        origin: Pose of the lower-left corner of cell (0, 0) in `header.frame_id`
            (identity when None).
        map_load_time: (sec, nanosec) when the grid was (re)allocated.
        padding: If given, the (start, stop) byte ranges of alignment padding are appended.

    Returns:
        Bytes equal to `serialize_message` of the equivalent `OccupancyGrid`.

    Raises:
        ValueError: `data` is not two-dimensional.
    """
    grid = np.ascontiguousarray(data, dtype=np.int8)
    if grid.ndim != 2:
        raise ValueError(f'occupancy grid data must have shape (height, width), got {grid.shape}')
    height, width = grid.shape
    writer = _CdrWriter(padding)
    writer.header(header)
    writer.pack('iI', 4, *map_load_time)
    writer.pack('fII', 4, resolution, width, height)
    writer.pose(origin if origin is not None else PoseSpec())
    writer.sequence(grid, grid.size, 1)
    return writer.getvalue()
