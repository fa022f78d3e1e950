"""FRI 1.x (KUKA LWR4+, KRC2lr) datagrams: the fixed binary layouts and their codecs.

The layout is re-implemented from the facts in ``reference/methods.md`` section 3
(little-endian, IEEE single floats, no implicit padding). The controller sends a
916-byte measurement datagram every cycle; the client answers with a 376-byte
command datagram. Arrays are stored as float64 numpy arrays in the dataclasses
(every float32 value is exactly representable) and rounded to float32 on encode.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from phasemodels.exceptions import MalformedDatagram

MEASUREMENT_ID = 0x2006
COMMAND_ID = 0x1005
MEASUREMENT_SIZE = 916
COMMAND_SIZE = 376
SEQUENCE_MODULUS = 65536
JOINTS = 7
KRL_SIZE = 16


class FriState(enum.IntEnum):
    """Interface state (``$FriState``): commands are executed only in ``CMD``."""

    OFF = 0
    MON = 1
    CMD = 2


class FriQuality(enum.IntEnum):
    """Link quality as judged by the controller; commanding needs at least ``OK`` (= ``GOOD``)."""

    UNACCEPTABLE = 0
    BAD = 1
    OK = 2
    GOOD = 2
    PERFECT = 3


class FriControl(enum.IntEnum):
    """Active controller (``$stiffness.strategy`` 10/20/30)."""

    OTHER = 0
    POSITION = 1
    CART_IMPEDANCE = 2
    JOINT_IMPEDANCE = 3


class CommandFlags(enum.IntFlag):
    """Bits of ``cmdFlags``: which command fields the controller uses."""

    JNTPOS = 0x0001
    JNTTRQ = 0x0004
    JNTSTIFF = 0x0010
    JNTDAMP = 0x0020
    CARTPOS = 0x0100
    TCPFT = 0x0400
    CARTSTIFF = 0x1000
    CARTDAMP = 0x2000


CARTESIAN_IMPEDANCE_FLAGS = (
    CommandFlags.CARTPOS | CommandFlags.TCPFT | CommandFlags.CARTSTIFF | CommandFlags.CARTDAMP
)

# FRI orders wrenches (Fx, Fy, Fz, Tz, Ty, Tx); the project uses (fx, fy, fz, tx, ty, tz).
# The permutation is its own inverse.
_WRENCH_PERMUTATION = np.array([0, 1, 2, 5, 4, 3])


def _identity_frame() -> np.ndarray:
    return np.hstack([np.eye(3), np.zeros((3, 1))])


def _zeros(*shape: int):
    return lambda: np.zeros(shape)


class Layout:
    """A fixed binary layout: ordered fields ``(name, struct code, shape)``.

    Builds the ``struct.Struct`` and the byte offset of every field, so the codecs
    and the tests share one table.
    """

    _SIZES = {"H": 2, "I": 4, "i": 4, "f": 4}

    def __init__(self, spec: tuple[tuple[str, str, tuple[int, ...]], ...]) -> None:
        self.fields = spec
        counts = [int(np.prod(shape)) for _, _, shape in spec]
        codes = (f"{n if n > 1 else ''}{code}" for n, (_, code, _) in zip(counts, spec))
        self.struct = struct.Struct("<" + "".join(codes))
        self.offsets: dict[str, int] = {}
        self.slices: dict[str, slice] = {}
        offset = index = 0
        float_offsets = []
        for name, code, shape in spec:
            count = int(np.prod(shape))
            self.offsets[name] = offset
            self.slices[name] = slice(index, index + count)
            if code == "f":
                float_offsets.extend(range(offset, offset + 4 * count, 4))
            offset += self._SIZES[code] * count
            index += count
        self.size = offset
        self.float_offsets = np.array(float_offsets)
        self._value_names = np.array([name for name, _, shape in spec for _ in range(int(np.prod(shape)))])

    def field_of_value(self, index: int) -> str:
        """Name of the field that holds flat value number ``index``."""
        return str(self._value_names[index])


_KRL = (("krl_real", "f", (KRL_SIZE,)), ("krl_int", "i", (KRL_SIZE,)), ("krl_bool", "H", ()), ("krl_fill", "H", ()))
_HEADER = (("send_seq", "H", ()), ("refl_seq", "H", ()), ("packet_size", "H", ()), ("datagram_id", "H", ()))

MEASUREMENT_LAYOUT = Layout(
    _HEADER
    + _KRL
    + (
        ("timestamp", "f", ()),
        ("state", "H", ()),
        ("quality", "H", ()),
        ("desired_msr_sample_time", "f", ()),
        ("desired_cmd_sample_time", "f", ()),
        ("safety_limits", "f", ()),
        ("answer_rate", "f", ()),
        ("latency", "f", ()),
        ("jitter", "f", ()),
        ("miss_rate", "f", ()),
        ("miss_counter", "I", ()),
        ("power", "H", ()),
        ("control", "H", ()),
        ("error", "H", ()),
        ("warning", "H", ()),
        ("temperature", "f", (JOINTS,)),
        ("msr_jnt_pos", "f", (JOINTS,)),
        ("msr_cart_pos", "f", (3, 4)),
        ("cmd_jnt_pos", "f", (JOINTS,)),
        ("cmd_jnt_pos_fri_offset", "f", (JOINTS,)),
        ("cmd_cart_pos", "f", (3, 4)),
        ("cmd_cart_pos_fri_offset", "f", (3, 4)),
        ("msr_jnt_trq", "f", (JOINTS,)),
        ("est_ext_jnt_trq", "f", (JOINTS,)),
        ("est_ext_tcp_ft", "f", (6,)),
        ("jacobian", "f", (6, JOINTS)),
        ("mass_matrix", "f", (JOINTS, JOINTS)),
        ("gravity", "f", (JOINTS,)),
    )
)

COMMAND_LAYOUT = Layout(
    _HEADER
    + _KRL
    + (
        ("cmd_flags", "I", ()),
        ("jnt_pos", "f", (JOINTS,)),
        ("cart_pos", "f", (3, 4)),
        ("add_jnt_trq", "f", (JOINTS,)),
        ("add_tcp_ft", "f", (6,)),
        ("jnt_stiffness", "f", (JOINTS,)),
        ("jnt_damping", "f", (JOINTS,)),
        ("cart_stiffness", "f", (6,)),
        ("cart_damping", "f", (6,)),
    )
)

_FIXED = {"packet_size", "datagram_id", "krl_fill"}


def _encode(datagram: object, layout: Layout, size: int, datagram_id: int) -> bytes:
    """Pack ``datagram``'s fields in ``layout`` order; shapes and finiteness are checked."""
    values: list = []
    for name, code, shape in layout.fields:
        if name == "packet_size":
            values.append(size)
        elif name == "datagram_id":
            values.append(datagram_id)
        elif name == "krl_fill":
            values.append(0)
        elif shape:
            array = np.asarray(getattr(datagram, name), dtype=np.float64)
            if array.shape != shape:
                raise ValueError(f"{type(datagram).__name__}.{name}: shape {array.shape}, expected {shape}")
            if not np.isfinite(array).all():
                raise ValueError(f"{type(datagram).__name__}.{name}: non-finite value")
            values.extend(array.astype(np.int64).ravel().tolist() if code != "f" else array.ravel().tolist())
        else:
            value = getattr(datagram, name)
            values.append(float(value) if code == "f" else int(value))
    try:
        return layout.struct.pack(*values)
    except struct.error as error:
        raise ValueError(f"{type(datagram).__name__}: a field does not fit its wire type ({error})") from None


def _decode(data: bytes, layout: Layout, size: int, datagram_id: int, kind: str) -> dict:
    """Validate and unpack ``data`` into keyword arguments for the datagram dataclass."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MalformedDatagram(f"{kind} datagram: expected bytes, got {type(data).__name__}")
    if len(data) != size:
        raise MalformedDatagram(f"{kind} datagram: {len(data)} bytes, expected {size}")
    values = np.array(layout.struct.unpack(data), dtype=np.float64)
    received_id = int(values[layout.slices["datagram_id"]][0])
    if received_id != datagram_id:
        raise MalformedDatagram(f"{kind} datagram: datagramId 0x{received_id:04x}, expected 0x{datagram_id:04x}")
    packet_size = int(values[layout.slices["packet_size"]][0])
    if packet_size != size:
        raise MalformedDatagram(f"{kind} datagram: packetSize field {packet_size}, expected {size}")
    finite = np.isfinite(values)
    if not finite.all():
        name = layout.field_of_value(int(np.argmin(finite)))
        raise MalformedDatagram(f"{kind} datagram: non-finite value in {name}")
    arguments = {}
    for name, code, shape in layout.fields:
        if name in _FIXED:
            continue
        chunk = values[layout.slices[name]]
        if shape:
            arguments[name] = chunk.reshape(shape) if code == "f" else chunk.astype(np.int64).reshape(shape)
        else:
            arguments[name] = float(chunk[0]) if code == "f" else int(chunk[0])
    return arguments


@dataclass
class MeasurementDatagram:
    """tFriMsrData, controller -> client, 916 bytes, id 0x2006.

    Frames (``msr_cart_pos`` ...) are ``(3, 4)`` homogeneous frames ``[R | p]``,
    row-major on the wire; ``est_ext_tcp_ft`` is in FRI order ``(Fx, Fy, Fz, Tz, Ty, Tx)``;
    ``jacobian`` is ``(6, 7)`` with rows ``X, Y, Z, RZ, RY, RX``; ``mass_matrix`` is ``(7, 7)``.
    ``state``, ``quality`` and ``control`` are raw integers (compare with ``FriState`` etc.;
    unknown values such as 0xFFFF = INVALID are kept, not rejected).
    """

    send_seq: int = 0
    refl_seq: int = 0
    krl_real: np.ndarray = field(default_factory=_zeros(KRL_SIZE))
    krl_int: np.ndarray = field(default_factory=lambda: np.zeros(KRL_SIZE, dtype=np.int64))
    krl_bool: int = 0
    timestamp: float = 0.0
    state: int = FriState.OFF
    quality: int = FriQuality.UNACCEPTABLE
    desired_msr_sample_time: float = 0.01
    desired_cmd_sample_time: float = 0.01
    safety_limits: float = 0.0
    answer_rate: float = 0.0
    latency: float = 0.0
    jitter: float = 0.0
    miss_rate: float = 0.0
    miss_counter: int = 0
    power: int = 0
    control: int = FriControl.OTHER
    error: int = 0
    warning: int = 0
    temperature: np.ndarray = field(default_factory=_zeros(JOINTS))
    msr_jnt_pos: np.ndarray = field(default_factory=_zeros(JOINTS))
    msr_cart_pos: np.ndarray = field(default_factory=_identity_frame)
    cmd_jnt_pos: np.ndarray = field(default_factory=_zeros(JOINTS))
    cmd_jnt_pos_fri_offset: np.ndarray = field(default_factory=_zeros(JOINTS))
    cmd_cart_pos: np.ndarray = field(default_factory=_identity_frame)
    cmd_cart_pos_fri_offset: np.ndarray = field(default_factory=_zeros(3, 4))
    msr_jnt_trq: np.ndarray = field(default_factory=_zeros(JOINTS))
    est_ext_jnt_trq: np.ndarray = field(default_factory=_zeros(JOINTS))
    est_ext_tcp_ft: np.ndarray = field(default_factory=_zeros(6))
    jacobian: np.ndarray = field(default_factory=_zeros(6, JOINTS))
    mass_matrix: np.ndarray = field(default_factory=_zeros(JOINTS, JOINTS))
    gravity: np.ndarray = field(default_factory=_zeros(JOINTS))

    def encode(self) -> bytes:
        """The 916-byte wire form; raises ``ValueError`` on a wrong shape or a non-finite value."""
        return _encode(self, MEASUREMENT_LAYOUT, MEASUREMENT_SIZE, MEASUREMENT_ID)

    @classmethod
    def decode(cls, data: bytes) -> MeasurementDatagram:
        """Parse a received datagram; raises ``MalformedDatagram`` saying what is wrong."""
        return cls(**_decode(data, MEASUREMENT_LAYOUT, MEASUREMENT_SIZE, MEASUREMENT_ID, "measurement"))


@dataclass
class CommandDatagram:
    """tFriCmdData, client -> controller, 376 bytes, id 0x1005.

    ``cart_pos`` is a ``(3, 4)`` frame; ``add_tcp_ft`` is in FRI order
    ``(Fx, Fy, Fz, Tz, Ty, Tx)``; ``cart_stiffness``/``cart_damping`` are
    ``(x, y, z, a=Rz, b=Ry, c=Rx)``. ``refl_seq`` echoes the answered measurement's
    ``send_seq``.
    """

    send_seq: int = 0
    refl_seq: int = 0
    krl_real: np.ndarray = field(default_factory=_zeros(KRL_SIZE))
    krl_int: np.ndarray = field(default_factory=lambda: np.zeros(KRL_SIZE, dtype=np.int64))
    krl_bool: int = 0
    cmd_flags: int = 0
    jnt_pos: np.ndarray = field(default_factory=_zeros(JOINTS))
    cart_pos: np.ndarray = field(default_factory=_identity_frame)
    add_jnt_trq: np.ndarray = field(default_factory=_zeros(JOINTS))
    add_tcp_ft: np.ndarray = field(default_factory=_zeros(6))
    jnt_stiffness: np.ndarray = field(default_factory=_zeros(JOINTS))
    jnt_damping: np.ndarray = field(default_factory=_zeros(JOINTS))
    cart_stiffness: np.ndarray = field(default_factory=_zeros(6))
    cart_damping: np.ndarray = field(default_factory=_zeros(6))

    def encode(self) -> bytes:
        """The 376-byte wire form; raises ``ValueError`` on a wrong shape or a non-finite value."""
        return _encode(self, COMMAND_LAYOUT, COMMAND_SIZE, COMMAND_ID)

    @classmethod
    def decode(cls, data: bytes) -> CommandDatagram:
        """Parse a received datagram; raises ``MalformedDatagram`` saying what is wrong."""
        return cls(**_decode(data, COMMAND_LAYOUT, COMMAND_SIZE, COMMAND_ID, "command"))


def sequence_distance(newer: int, older: int) -> int:
    """How many steps ``newer`` is ahead of ``older`` on the 16-bit counter, in ``(-32768, 32768]``."""
    distance = (newer - older) % SEQUENCE_MODULUS
    return distance - SEQUENCE_MODULUS if distance > SEQUENCE_MODULUS // 2 else distance


def frame_to_pose(frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a ``(3, 4)`` frame ``[R | p]`` into position ``(3,)`` and quaternion ``(4,)`` (qx, qy, qz, qw).

    The float32 rotation block is not exactly orthonormal; scipy projects it to
    the nearest rotation.
    """
    frame = np.asarray(frame, dtype=np.float64)
    if frame.shape != (3, 4):
        raise ValueError(f"frame: shape {frame.shape}, expected (3, 4)")
    return frame[:, 3].copy(), Rotation.from_matrix(frame[:, :3]).as_quat()


def pose_to_frame(position: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    """Build the ``(3, 4)`` frame from position ``(3,)`` and quaternion ``(4,)`` (qx, qy, qz, qw)."""
    position = np.asarray(position, dtype=np.float64)
    quaternion = np.asarray(quaternion, dtype=np.float64)
    if position.shape != (3,) or quaternion.shape != (4,):
        raise ValueError(
            f"pose: position shape {position.shape} and quaternion shape {quaternion.shape}, expected (3,) and (4,)"
        )
    return np.hstack([Rotation.from_quat(quaternion).as_matrix(), position[:, None]])


def wrench_from_fri(fri_wrench: np.ndarray) -> np.ndarray:
    """``(Fx, Fy, Fz, Tz, Ty, Tx)`` (FRI order) -> ``(fx, fy, fz, tx, ty, tz)``; works on ``(..., 6)``."""
    return np.asarray(fri_wrench, dtype=np.float64)[..., _WRENCH_PERMUTATION]


def wrench_to_fri(wrench: np.ndarray) -> np.ndarray:
    """``(fx, fy, fz, tx, ty, tz)`` -> ``(Fx, Fy, Fz, Tz, Ty, Tx)`` (FRI order); works on ``(..., 6)``."""
    return np.asarray(wrench, dtype=np.float64)[..., _WRENCH_PERMUTATION]
