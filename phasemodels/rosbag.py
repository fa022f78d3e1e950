"""Demonstrations from ROS bags: a pose topic and a wrench topic, aligned in time.

Reads ROS 1 ``.bag`` files and ROS 2 bags (a directory with ``metadata.yaml``, or a
single ``.mcap`` / ``.db3`` file) with the pure-Python ``rosbags`` package. Poses are
``geometry_msgs/PoseStamped`` or ``geometry_msgs/TransformStamped``, wrenches
``geometry_msgs/WrenchStamped``; each sample is placed at its header stamp, not at
the time the recorder received it. The wrench is used as recorded: it must already
be in base-frame axes, as DESIGN.md section 4 asks of files (no tf lookup is done).
"""

from __future__ import annotations

import os
import sqlite3
import struct
from collections.abc import Callable
from pathlib import Path

import apsw
import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1 import ReaderError as Rosbag1ReaderError
from rosbags.rosbag2 import ReaderError as Rosbag2ReaderError
from rosbags.typesys import Stores, get_typestore

from phasemodels.demonstration import FORCE_NAMES, POSITION_NAMES, ROTATION_NAMES, TORQUE_NAMES, Demonstration
from phasemodels.io import DemonstrationFileError
from phasemodels.orientation import QUATERNION_NORM_TOLERANCE, as_orientation_reference, quaternions_to_chart

__all__ = ["POSE_MESSAGE_TYPES", "WRENCH_MESSAGE_TYPE", "load_rosbag"]

NANOSECONDS = 1_000_000_000


def _pose_stamped_values(message) -> tuple[float, ...]:
    position, orientation = message.pose.position, message.pose.orientation
    return (position.x, position.y, position.z, orientation.x, orientation.y, orientation.z, orientation.w)


def _transform_stamped_values(message) -> tuple[float, ...]:
    translation, rotation = message.transform.translation, message.transform.rotation
    return (translation.x, translation.y, translation.z, rotation.x, rotation.y, rotation.z, rotation.w)


def _wrench_stamped_values(message) -> tuple[float, ...]:
    force, torque = message.wrench.force, message.wrench.torque
    return (force.x, force.y, force.z, torque.x, torque.y, torque.z)


# Message type -> (x, y, z, qx, qy, qz, qw) of one message.
POSE_MESSAGE_TYPES: dict[str, Callable] = {
    "geometry_msgs/msg/PoseStamped": _pose_stamped_values,
    "geometry_msgs/msg/TransformStamped": _transform_stamped_values,
}
WRENCH_MESSAGE_TYPE = "geometry_msgs/msg/WrenchStamped"
# What the readers raise on a bag that is not one: their own errors, and what their parsers
# raise on arbitrary bytes (a metadata.yaml that is not UTF-8 is a UnicodeDecodeError,
# a truncated record a struct.error or an index past the end, a garbled length an
# OverflowError or, when it is merely huge, a MemoryError, a damaged ROS 1 header one
# of the reader's assertions, a damaged ROS 2 database an error of sqlite3 or of apsw
# (the SQLite binding rosbags reads with), a garbled message definition a TypeError or
# an AttributeError).
_READ_ERRORS = (
    AnyReaderError, Rosbag1ReaderError, Rosbag2ReaderError, OSError, ValueError, KeyError, IndexError,
    EOFError, struct.error, ArithmeticError, MemoryError, AssertionError, TypeError, AttributeError,
    sqlite3.Error, apsw.Error,
)


def load_rosbag(
    path: str | os.PathLike,
    pose_topic: str,
    wrench_topic: str,
    orientation_reference: np.ndarray | None = None,
    *,
    torque: bool = True,
) -> Demonstration:
    """Read a demonstration from the pose and wrench topics of a ROS 1 or ROS 2 bag.

    The time base is the pose topic's header stamps, restricted to the span in which
    wrench samples exist on both sides; the wrench is linearly interpolated onto
    those stamps and time starts at 0 s at the first kept pose.

    Args:
        path: a ``.bag`` file, a ROS 2 bag directory, or a ``.mcap``/``.db3`` file.
        pose_topic: ``PoseStamped`` or ``TransformStamped`` topic of the tool pose.
        wrench_topic: ``WrenchStamped`` topic of the wrench on the tool.
        orientation_reference: ``(4,)`` quaternion (scalar last) that the rotation
            chart is relative to; by default the first kept pose's orientation.
        torque: keep ``tx, ty, tz`` next to ``fx, fy, fz`` in the wrench.

    Returns:
        A Demonstration with state ``x, y, z, rx, ry, rz`` (``(L, 6)``), wrench
        ``fx, fy, fz[, tx, ty, tz]``, no phase, and ``name = str(path)``.

    Raises:
        DemonstrationFileError: the bag cannot be read, a topic is missing (the
            message lists the topics there are) or has the wrong type, a message
            holds a non-finite value or a non-unit quaternion, stamps repeat, or
            fewer than 3 pose samples lie inside the wrench topic's span.
    """
    path = Path(path)
    reference = None if orientation_reference is None else as_orientation_reference(orientation_reference)
    if not path.exists():
        raise DemonstrationFileError(path, "bag does not exist")
    # Only used for bags that do not embed their message definitions.
    default_typestore = get_typestore(Stores.ROS1_NOETIC if path.suffix == ".bag" else Stores.ROS2_HUMBLE)
    try:
        with AnyReader([path], default_typestore=default_typestore) as reader:
            pose_stamps, pose = _read_topic(path, reader, pose_topic, "pose", POSE_MESSAGE_TYPES)
            wrench_stamps, wrench = _read_topic(
                path, reader, wrench_topic, "wrench", {WRENCH_MESSAGE_TYPE: _wrench_stamped_values}
            )
    except DemonstrationFileError:
        raise
    except _READ_ERRORS as error:
        reason = " ".join(str(error).split()) or type(error).__name__
        raise DemonstrationFileError(path, f"cannot read the bag ({reason})") from None
    _check_quaternion_norms(path, pose_topic, pose[:, 3:])
    time, kept, aligned_wrench = _align(path, pose_stamps, wrench_stamps, wrench, pose_topic, wrench_topic)
    quaternions = pose[kept, 3:]
    if reference is None:
        reference = quaternions[0] / np.linalg.norm(quaternions[0])
    state = np.concatenate([pose[kept, :3], quaternions_to_chart(quaternions, reference)], axis=1)
    wrench_names = FORCE_NAMES + (TORQUE_NAMES if torque else ())
    return Demonstration(
        time=time,
        state=state,
        wrench=aligned_wrench[:, : len(wrench_names)],
        name=str(path),
        state_names=POSITION_NAMES + ROTATION_NAMES,
        wrench_names=wrench_names,
        orientation_reference=reference,
    )


def _read_topic(
    path: Path, reader: AnyReader, topic: str, role: str, extractors: dict[str, Callable]
) -> tuple[np.ndarray, np.ndarray]:
    """Header stamps ``(N,)`` int64 ns and values ``(N, V)`` of one topic, in stamp order."""
    connections = [connection for connection in reader.connections if connection.topic == topic]
    if not connections:
        present = ", ".join(
            f"{name} ({info.msgtype})" for name, info in sorted(reader.topics.items())
        ) or "none"
        raise DemonstrationFileError(path, f"no {role} topic {topic!r}; the bag's topics are: {present}")
    for connection in connections:
        if connection.msgtype not in extractors:
            raise DemonstrationFileError(
                path,
                f"{role} topic {topic!r} carries {connection.msgtype}; expected "
                + " or ".join(extractors),
            )
    stamps, values = [], []
    for connection, _, raw in reader.messages(connections=connections):
        message = reader.deserialize(raw, connection.msgtype)
        stamps.append(message.header.stamp.sec * NANOSECONDS + message.header.stamp.nanosec)
        values.append(extractors[connection.msgtype](message))
    if not stamps:
        raise DemonstrationFileError(path, f"{role} topic {topic!r} has no messages")
    stamps = np.array(stamps, dtype=np.int64)
    order = np.argsort(stamps, kind="stable")
    stamps, values = stamps[order], np.array(values, dtype=np.float64)[order]
    finite = np.isfinite(values).all(axis=1)
    if not finite.all():
        index = int(np.argmin(finite))
        raise DemonstrationFileError(
            path,
            f"{role} topic {topic!r}: message {index + 1} (in stamp order, stamped "
            f"{_stamp_text(stamps[index])}) holds a non-finite value: {values[index].tolist()}",
        )
    repeated = np.flatnonzero(np.diff(stamps) == 0)
    if repeated.size:
        raise DemonstrationFileError(
            path,
            f"{role} topic {topic!r}: two messages share the header stamp "
            f"{_stamp_text(stamps[repeated[0]])}; header stamps must be set and distinct",
        )
    return stamps, values


def _stamp_text(stamp: int) -> str:
    """A header stamp in ns as exact decimal seconds."""
    seconds, nanoseconds = divmod(int(stamp), NANOSECONDS)
    return f"{seconds}.{nanoseconds:09d} s"


def _check_quaternion_norms(path: Path, topic: str, quaternions: np.ndarray) -> None:
    with np.errstate(over="ignore"):  # a huge component has an infinite norm: reported below
        norms = np.linalg.norm(quaternions, axis=1)
    off = np.abs(norms - 1.0) > QUATERNION_NORM_TOLERANCE
    if off.any():
        index = int(np.argmax(off))
        raise DemonstrationFileError(
            path,
            f"pose topic {topic!r}: message {index + 1} (in stamp order) has a quaternion of "
            f"norm {norms[index]:.6g}; expected a unit quaternion (tolerance {QUATERNION_NORM_TOLERANCE:g})",
        )


def _align(
    path: Path,
    pose_stamps: np.ndarray,
    wrench_stamps: np.ndarray,
    wrench: np.ndarray,
    pose_topic: str,
    wrench_topic: str,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pose samples inside the wrench span, and the wrench linearly interpolated onto them.

    Returns:
        time ``(L,)`` s from the first kept pose, the kept pose mask ``(N,)``, and the
        interpolated wrench ``(L, 6)``.
    """
    kept = (pose_stamps >= wrench_stamps[0]) & (pose_stamps <= wrench_stamps[-1])
    count = int(kept.sum())
    if count < 3:
        raise DemonstrationFileError(
            path,
            f"only {count} of {len(pose_stamps)} samples of pose topic {pose_topic!r} lie within "
            f"the span of wrench topic {wrench_topic!r} ({_stamp_text(wrench_stamps[0])} to "
            f"{_stamp_text(wrench_stamps[-1])}); at least 3 are needed",
        )
    origin = pose_stamps[kept][0]
    # Subtract in integer nanoseconds first: epoch stamps in float64 seconds keep only ~0.2 us.
    time = (pose_stamps[kept] - origin) / NANOSECONDS
    wrench_time = (wrench_stamps - origin) / NANOSECONDS
    left = np.clip(np.searchsorted(wrench_time, time, side="right") - 1, 0, len(wrench_time) - 2)
    weight = ((time - wrench_time[left]) / (wrench_time[left + 1] - wrench_time[left]))[:, None]
    return time, kept, (1.0 - weight) * wrench[left] + weight * wrench[left + 1]
