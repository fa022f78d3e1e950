"""FRI 1.x (KUKA LWR4+) support: datagram codecs and the UDP client backend.

The fake controller lives in ``robot.fri.fake`` (not imported here, so that
``python -m robot.fri.fake`` runs cleanly).
"""

from robot.fri.client import DEFAULT_PORT, FRIBackend, LinkStats
from robot.fri.datagrams import (
    CARTESIAN_IMPEDANCE_FLAGS,
    CommandDatagram,
    CommandFlags,
    FriControl,
    FriQuality,
    FriState,
    MalformedDatagram,
    MeasurementDatagram,
    frame_to_pose,
    pose_to_frame,
    wrench_from_fri,
    wrench_to_fri,
)

__all__ = [
    "CARTESIAN_IMPEDANCE_FLAGS",
    "DEFAULT_PORT",
    "CommandDatagram",
    "CommandFlags",
    "FRIBackend",
    "FriControl",
    "FriQuality",
    "FriState",
    "LinkStats",
    "MalformedDatagram",
    "MeasurementDatagram",
    "frame_to_pose",
    "pose_to_frame",
    "wrench_from_fri",
    "wrench_to_fri",
]
