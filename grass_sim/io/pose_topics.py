# SPDX-License-Identifier: Apache-2.0
"""The PoseStamped and Odometry topics of an opened bag, decoded: tracks and messages.

No rclpy: CDR is decoded with `mcap_ros2.decoder.DecoderFactory` from the schema text stored
in the bag (falling back to the installed `.msg` files when a bag lacks a usable schema).
`pose_tracks` gives one `PoseTrack` per topic (arrays, cleaned: non-finite poses dropped,
quaternions normalised, Odometry velocities rotated into the pose frame); `pose_messages`
gives each message as stored (`PoseMessage`), for the replay to apply the node's input rules.
Problems are appended to `BagContents.warnings`, one line each. Times are integer nanoseconds,
positions metres, velocities m/s.
"""

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, NamedTuple

from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory
import numpy as np

from grass_sim.errors import GrassSimError
from grass_sim.io.bag_contents import BagContents
from grass_sim.io.mcap_scan import one_line
from grass_sim.io.ros_types import message_definition

POSE_STAMPED = 'geometry_msgs/msg/PoseStamped'
ODOMETRY = 'nav_msgs/msg/Odometry'
POSE_TYPES = (POSE_STAMPED, ODOMETRY)


@dataclass
class PoseTrack:
    """The poses of one PoseStamped or Odometry topic, in log-time order.

    Attributes:
        t_ns: (K,) int64 header stamp in ns, or the log time where the stamp is zero.
        log_time_ns: (K,) int64 log (receive) time in ns.
        position: (K, 3) float64 metres in `frame_id`.
        orientation: (K, 4) float64 unit quaternions, x y z w.
        velocity: (K, 3) float64 m/s in `frame_id` (Odometry twist.linear, given in
            `child_frame_id`, rotated by the pose orientation), or None for PoseStamped.
    """

    topic: str
    type_name: str
    frame_id: str
    child_frame_id: str
    t_ns: np.ndarray
    log_time_ns: np.ndarray
    position: np.ndarray
    orientation: np.ndarray
    velocity: np.ndarray | None

    def __len__(self) -> int:
        """Number of poses K."""
        return int(self.t_ns.shape[0])


def _decoder(contents: BagContents, type_name: str, schema_id: int):
    """A CDR decoder for `type_name`: the bag's schema, else the installed definition."""
    factory = DecoderFactory()
    encoding, text = contents.schemas.get(type_name, ('', ''))
    if encoding == 'ros2msg' and text:
        try:
            schema = Schema(id=schema_id, name=type_name, encoding='ros2msg',
                            data=text.encode('utf-8'))
            decoder = factory.decoder_for('cdr', schema)
            if decoder is not None:
                return decoder
        except Exception as exc:  # noqa: BLE001 - bad schema text: fall back below
            contents.warnings.append(
                f'{contents.path}: schema of {type_name} does not parse ({one_line(exc)}); '
                'using the installed definition')
    try:
        local = Schema(id=schema_id, name=type_name, encoding='ros2msg',
                       data=message_definition(type_name).encode('utf-8'))
        return factory.decoder_for('cdr', local)
    except GrassSimError as exc:
        contents.warnings.append(f'{contents.path}: cannot decode {type_name}: {exc}')
        return None


def _stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _pose_row(msg: Any, type_name: str) -> tuple:
    """(stamp ns, frame, child frame, position, quaternion xyzw, body linear velocity|None)."""
    pose = msg.pose.pose if type_name == ODOMETRY else msg.pose
    p, q = pose.position, pose.orientation
    velocity = None
    child = ''
    if type_name == ODOMETRY:
        v = msg.twist.twist.linear
        velocity = (v.x, v.y, v.z)
        child = msg.child_frame_id
    return (_stamp_ns(msg.header), msg.header.frame_id, child, (p.x, p.y, p.z),
            (q.x, q.y, q.z, q.w), velocity)


def rotate_by_quaternion(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors `v` (K, 3) by unit quaternions `q` (K, 4, x y z w): q v q*."""
    u, w = q[:, :3], q[:, 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _unit_quaternions(q: np.ndarray) -> tuple[np.ndarray, int]:
    """Normalised quaternions; zero or non-finite ones become identity. Returns (q, #bad)."""
    norm = np.linalg.norm(q, axis=1)
    bad = ~(np.isfinite(norm) & (norm > 1e-12))
    out = np.divide(q, np.where(bad, 1.0, norm)[:, None])
    out[bad] = (0.0, 0.0, 0.0, 1.0)
    return out, int(bad.sum())


def _decoded(contents: BagContents, topic: str, type_name: str, schema_id: int) -> list:
    """The messages of one pose topic with their decoded form (or the exception decoding
    raised, or None without a decoder), decoded once per bag (`BagContents.decoded`)."""
    cached = contents.decoded.get(topic)
    if cached is not None:
        return cached
    decode = _decoder(contents, type_name, schema_id)
    out = []
    for message in contents.messages:
        if message.topic != topic:
            continue
        try:
            out.append((message, None if decode is None else decode(message.data)))
        except Exception as exc:  # noqa: BLE001 - corrupt payload: the callers count it
            out.append((message, exc))
    contents.decoded[topic] = out
    return out


def _decode_rows(contents: BagContents, topic: str, type_name: str, schema_id: int) -> tuple:
    """Decoded pose rows of one topic and their log times; undecodable messages are counted."""
    rows, log_times, failed = [], [], 0
    for message, msg in _decoded(contents, topic, type_name, schema_id):
        if msg is None:
            return [], []
        try:
            if isinstance(msg, Exception):
                raise msg
            rows.append(_pose_row(msg, type_name))
            log_times.append(message.log_time_ns)
        except Exception:  # noqa: BLE001 - corrupt payload: skip the message
            failed += 1
    if failed:
        contents.warnings.append(
            f'{contents.path}: {failed} messages on {topic} do not decode as {type_name}; '
            'skipped')
    return rows, log_times


def _build_track(contents: BagContents, topic: str, type_name: str, rows: list,
                 log_times: list) -> PoseTrack | None:
    log_ns = np.asarray(log_times, dtype=np.int64)
    stamps = np.asarray([r[0] for r in rows], dtype=np.int64)
    position = np.asarray([r[3] for r in rows], dtype=np.float64).reshape(-1, 3)
    keep = np.isfinite(position).all(axis=1)
    if not keep.all():
        contents.warnings.append(
            f'{contents.path}: {int((~keep).sum())} poses on {topic} are not finite; dropped')
    if not keep.any():
        return None
    quat = np.asarray([r[4] for r in rows], dtype=np.float64).reshape(-1, 4)[keep]
    quat, bad = _unit_quaternions(quat)
    if bad:
        contents.warnings.append(
            f'{contents.path}: {bad} orientations on {topic} are zero or not finite; '
            'identity used')
    velocity = None
    if type_name == ODOMETRY:
        body = np.asarray([r[5] for r in rows], dtype=np.float64).reshape(-1, 3)[keep]
        velocity = rotate_by_quaternion(quat, np.nan_to_num(body))
    frames = [r[1] for r, k in zip(rows, keep) if k]
    if len(set(frames)) > 1:
        contents.warnings.append(
            f'{contents.path}: {topic} changes frame_id ({sorted(set(frames))}); '
            f'using {frames[0]!r}')
    stamps, log_ns = stamps[keep], log_ns[keep]
    return PoseTrack(
        topic=topic, type_name=type_name, frame_id=frames[0],
        child_frame_id=next((r[2] for r in rows if r[2]), ''),
        t_ns=np.where(stamps != 0, stamps, log_ns), log_time_ns=log_ns,
        position=position[keep], orientation=quat, velocity=velocity)


def _skip_note(contents: BagContents, skipped: list[str]) -> None:
    if skipped:
        contents.warnings.append(
            f'{contents.path}: skipped {len(skipped)} non-pose topics: {", ".join(skipped)}')


def pose_tracks(
        contents: BagContents, topics: Iterable[str] | None = None) -> dict[str, PoseTrack]:
    """Tracks of every PoseStamped/Odometry topic of opened `contents` (or of `topics`).

    Problems are appended to `contents.warnings`; topics with nothing usable are left out.
    """
    wanted = None if topics is None else ({topics} if isinstance(topics, str) else set(topics))
    for topic in sorted((wanted or set()) - set(contents.topics)):
        contents.warnings.append(f'{contents.path}: requested topic {topic} is not in the bag')
    tracks: dict[str, PoseTrack] = {}
    skipped = []
    for index, (topic, info) in enumerate(sorted(contents.topics.items()), start=1):
        if wanted is not None and topic not in wanted:
            continue
        if info.type_name not in POSE_TYPES:
            skipped.append(f'{topic} ({info.type_name or "no schema"})')
            continue
        rows, log_times = _decode_rows(contents, topic, info.type_name, index)
        track = _build_track(contents, topic, info.type_name, rows, log_times) if rows else None
        if track is not None:
            tracks[topic] = track
    _skip_note(contents, skipped)
    return tracks


class PoseMessage(NamedTuple):
    """One PoseStamped or Odometry message as decoded, before any rule is applied.

    The fields are those of the message: nothing is dropped, normalised or rotated here, so
    that the replay applies the node's own input rules (`grass_sim.core.inputs`) to each message.
    """

    log_time_ns: int
    """Log (receive) time [ns]."""
    stamp_ns: int
    """Header stamp [ns] (0 when unset)."""
    frame_id: str
    """Header frame."""
    position: tuple[float, float, float]
    """Pose position in `frame_id` [m]."""
    orientation: tuple[float, float, float, float]
    """Pose orientation quaternion x y z w, as stored."""
    body_velocity: tuple[float, float, float] | None
    """Odometry twist.linear in the child frame [m/s]; None for PoseStamped."""
    body_angular: tuple[float, float, float] | None = None
    """Odometry twist.angular in the child frame [rad/s]; None for PoseStamped."""
    error: str | None = None
    """Why the message does not decode (the other fields are then empty), or None."""


def pose_messages(contents: BagContents, topic: str) -> list[PoseMessage]:
    """Every message of a PoseStamped or Odometry `topic`, decoded, in log-time order; an
    undecodable one is kept with its `error` (the node counts such a message as rejected)."""
    info = contents.topics.get(topic)
    if info is None or info.type_name not in POSE_TYPES:
        return []
    index = sorted(contents.topics).index(topic) + 1
    out = []
    for message, msg in _decoded(contents, topic, info.type_name, index):
        try:
            if msg is None:
                raise ValueError(f'no decoder for {info.type_name}')
            if isinstance(msg, Exception):
                raise msg
            stamp, frame, _child, position, orientation, velocity = _pose_row(
                msg, info.type_name)
            angular = None
            if info.type_name == ODOMETRY:
                a = msg.twist.twist.angular
                angular = (a.x, a.y, a.z)
            out.append(PoseMessage(message.log_time_ns, stamp, frame, position, orientation,
                                   velocity, angular))
        except Exception as exc:  # noqa: BLE001 - corrupt payload: counted by the caller
            out.append(PoseMessage(message.log_time_ns, 0, '', (0.0, 0.0, 0.0),
                                   (0.0, 0.0, 0.0, 1.0), None, None, one_line(exc)))
    return out
