"""FRI 1.x datagram layout and codecs, checked byte by byte against the documented offsets."""

import re
import struct

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from robot.fri.datagrams import (
    CARTESIAN_IMPEDANCE_FLAGS,
    COMMAND_ID,
    COMMAND_LAYOUT,
    COMMAND_SIZE,
    MEASUREMENT_ID,
    MEASUREMENT_LAYOUT,
    MEASUREMENT_SIZE,
    CommandDatagram,
    MalformedDatagram,
    MeasurementDatagram,
    frame_to_pose,
    pose_to_frame,
    sequence_distance,
    wrench_from_fri,
    wrench_to_fri,
)
from robot.fri.fake import corrupt

# The struct formats of reference/methods.md 3.8 and 3.9, written independently of the code.
DOCUMENTED_MEASUREMENT_FORMAT = "<4H16f16i2Hf2H3f4fI4H7f7f12f7f7f12f12f7f7f6f42f49f7f"
DOCUMENTED_COMMAND_FORMAT = "<4H16f16i2HI7f12f7f6f7f7f6f6f"


def expand(fmt: str) -> str:
    """'<2Hf' -> 'HHf', so formats that group counts differently compare equal."""
    return "".join(code * int(count or 1) for count, code in re.findall(r"(\d*)([a-zA-Z])", fmt))


def test_layouts_match_documented_formats_and_sizes():
    assert expand(MEASUREMENT_LAYOUT.struct.format) == expand(DOCUMENTED_MEASUREMENT_FORMAT)
    assert expand(COMMAND_LAYOUT.struct.format) == expand(DOCUMENTED_COMMAND_FORMAT)
    assert MEASUREMENT_LAYOUT.size == struct.calcsize(DOCUMENTED_MEASUREMENT_FORMAT) == MEASUREMENT_SIZE == 916
    assert COMMAND_LAYOUT.size == struct.calcsize(DOCUMENTED_COMMAND_FORMAT) == COMMAND_SIZE == 376


@pytest.mark.parametrize(
    "name, offset",
    [("krl_real", 8), ("krl_int", 72), ("krl_bool", 136), ("timestamp", 140), ("state", 144), ("quality", 146),
     ("desired_msr_sample_time", 148), ("answer_rate", 160), ("miss_counter", 176), ("power", 180),
     ("control", 182), ("temperature", 188), ("msr_jnt_pos", 216), ("msr_cart_pos", 244), ("cmd_jnt_pos", 292),
     ("cmd_cart_pos", 348), ("cmd_cart_pos_fri_offset", 396), ("msr_jnt_trq", 444), ("est_ext_jnt_trq", 472),
     ("est_ext_tcp_ft", 500), ("jacobian", 524), ("mass_matrix", 692), ("gravity", 888)],
)
def test_measurement_offsets(name, offset):
    assert MEASUREMENT_LAYOUT.offsets[name] == offset


@pytest.mark.parametrize(
    "name, offset",
    [("cmd_flags", 140), ("jnt_pos", 144), ("cart_pos", 172), ("add_jnt_trq", 220), ("add_tcp_ft", 248),
     ("jnt_stiffness", 272), ("jnt_damping", 300), ("cart_stiffness", 328), ("cart_damping", 352)],
)
def test_command_offsets(name, offset):
    assert COMMAND_LAYOUT.offsets[name] == offset


def handmade_measurement() -> bytearray:
    """A measurement datagram written field by field at the documented absolute offsets."""
    data = bytearray(MEASUREMENT_SIZE)
    struct.pack_into("<4H", data, 0, 65535, 17, MEASUREMENT_SIZE, MEASUREMENT_ID)
    struct.pack_into("<f", data, 8, 1.5)  # krl realData[0]
    struct.pack_into("<i", data, 72 + 15 * 4, -7)  # krl intData[15]
    struct.pack_into("<H", data, 136, 0b1000_0000_0000_0001)
    struct.pack_into("<fHH", data, 140, 12.25, 2, 3)  # timestamp, state CMD, quality PERFECT
    struct.pack_into("<ff", data, 148, 0.01, 0.01)
    struct.pack_into("<I", data, 176, 123456)
    struct.pack_into("<4H", data, 180, 0x7F, 2, 0, 5)
    struct.pack_into("<12f", data, 244, 1, 0, 0, 0.25, 0, 1, 0, -0.5, 0, 0, 1, 0.75)  # msrCartPos
    struct.pack_into("<6f", data, 500, 10.0, 20.0, 30.0, 3.0, 2.0, 1.0)  # estExtTcpFT: Fx Fy Fz Tz Ty Tx
    struct.pack_into("<f", data, 524 + (3 * 7 + 2) * 4, 4.5)  # jacobian[3, 2]
    struct.pack_into("<f", data, 692 + (6 * 7 + 5) * 4, -2.0)  # massMatrix[6, 5]
    struct.pack_into("<f", data, 912, 9.75)  # gravity[6], the last four bytes
    return data


def test_measurement_decodes_handmade_bytes_and_encodes_them_back_exactly():
    data = handmade_measurement()
    msr = MeasurementDatagram.decode(bytes(data))
    assert (msr.send_seq, msr.refl_seq, msr.krl_bool) == (65535, 17, 0b1000_0000_0000_0001)
    assert msr.krl_real[0] == 1.5 and msr.krl_int[15] == -7
    assert (msr.timestamp, msr.state, msr.quality, msr.miss_counter) == (12.25, 2, 3, 123456)
    assert (msr.power, msr.control, msr.error, msr.warning) == (0x7F, 2, 0, 5)
    np.testing.assert_array_equal(msr.msr_cart_pos, [[1, 0, 0, 0.25], [0, 1, 0, -0.5], [0, 0, 1, 0.75]])
    np.testing.assert_array_equal(msr.est_ext_tcp_ft, [10, 20, 30, 3, 2, 1])
    np.testing.assert_array_equal(wrench_from_fri(msr.est_ext_tcp_ft), [10, 20, 30, 1, 2, 3])
    assert msr.jacobian[3, 2] == 4.5 and msr.mass_matrix[6, 5] == -2.0 and msr.gravity[6] == 9.75
    assert msr.encode() == bytes(data)


def test_command_encodes_to_handmade_bytes_and_decodes_them_back():
    frame = np.array([[0, -1, 0, 0.5], [1, 0, 0, 0.25], [0, 0, 1, 0.125]])
    command = CommandDatagram(
        send_seq=3, refl_seq=65535, cmd_flags=int(CARTESIAN_IMPEDANCE_FLAGS), cart_pos=frame,
        add_tcp_ft=np.array([1.0, 2.0, 3.0, 6.0, 5.0, 4.0]), cart_damping=np.full(6, 0.75),
    )
    data = bytearray(COMMAND_SIZE)
    struct.pack_into("<4H", data, 0, 3, 65535, COMMAND_SIZE, COMMAND_ID)
    struct.pack_into("<I", data, 140, 0x0100 | 0x0400 | 0x1000 | 0x2000)
    struct.pack_into("<12f", data, 172, *frame.ravel())
    struct.pack_into("<6f", data, 248, 1.0, 2.0, 3.0, 6.0, 5.0, 4.0)
    struct.pack_into("<6f", data, 352, *[0.75] * 6)
    assert command.encode() == bytes(data)
    decoded = CommandDatagram.decode(bytes(data))
    assert (decoded.send_seq, decoded.refl_seq, decoded.cmd_flags) == (3, 65535, 0x3500)
    np.testing.assert_array_equal(decoded.cart_pos, frame)
    np.testing.assert_array_equal(decoded.add_tcp_ft, command.add_tcp_ft)
    np.testing.assert_array_equal(decoded.cart_stiffness, np.zeros(6))


def test_random_datagrams_round_trip_exactly():
    rng = np.random.default_rng(0)
    n_values = len(expand(DOCUMENTED_MEASUREMENT_FORMAT))
    for _ in range(20):
        data = bytearray(MEASUREMENT_LAYOUT.struct.pack(*rng.integers(0, 100, n_values).tolist()))
        struct.pack_into("<HH", data, 4, MEASUREMENT_SIZE, MEASUREMENT_ID)
        struct.pack_into("<H", data, 138, 0)  # the krl fill is always written as zero
        floats = rng.normal(size=len(MEASUREMENT_LAYOUT.float_offsets)).astype("<f4")
        for offset, value in zip(MEASUREMENT_LAYOUT.float_offsets, floats):
            data[offset : offset + 4] = value.tobytes()
        assert MeasurementDatagram.decode(bytes(data)).encode() == bytes(data)


@pytest.mark.parametrize("size", [0, 915, 917, COMMAND_SIZE])
def test_measurement_decode_rejects_wrong_size(size):
    data = bytes(handmade_measurement())
    data = (data + bytes(8))[:size]
    with pytest.raises(MalformedDatagram, match=f"{size} bytes, expected 916"):
        MeasurementDatagram.decode(data)


def test_decode_rejects_wrong_id_and_packet_size_field():
    data = handmade_measurement()
    struct.pack_into("<H", data, 6, COMMAND_ID)
    with pytest.raises(MalformedDatagram, match="datagramId 0x1005, expected 0x2006"):
        MeasurementDatagram.decode(bytes(data))
    data = handmade_measurement()
    struct.pack_into("<H", data, 4, 376)
    with pytest.raises(MalformedDatagram, match="packetSize field 376, expected 916"):
        MeasurementDatagram.decode(bytes(data))
    with pytest.raises(MalformedDatagram, match="916 bytes, expected 376"):
        CommandDatagram.decode(bytes(handmade_measurement()))


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize(
    "offset, field", [(500, "est_ext_tcp_ft"), (244, "msr_cart_pos"), (140, "timestamp"), (912, "gravity")]
)
def test_decode_rejects_non_finite_values_naming_the_field(value, offset, field):
    data = handmade_measurement()
    struct.pack_into("<f", data, offset, value)
    with pytest.raises(MalformedDatagram, match=f"non-finite value in {field}"):
        MeasurementDatagram.decode(bytes(data))


def test_command_decode_rejects_non_finite_wrench():
    data = bytearray(CommandDatagram().encode())
    struct.pack_into("<f", data, 248, np.nan)
    with pytest.raises(MalformedDatagram, match="non-finite value in add_tcp_ft"):
        CommandDatagram.decode(bytes(data))


def test_encode_rejects_wrong_shape_and_non_finite_values():
    with pytest.raises(ValueError, match=r"add_tcp_ft: shape \(3,\)"):
        CommandDatagram(add_tcp_ft=np.zeros(3)).encode()
    with pytest.raises(ValueError, match="cart_pos: non-finite"):
        CommandDatagram(cart_pos=np.full((3, 4), np.nan)).encode()
    with pytest.raises(ValueError, match="does not fit"):
        CommandDatagram(send_seq=65536).encode()


def test_every_fake_corruption_is_rejected():
    # The fake's corruptions must all be detectable, or "no corrupted datagram is answered" would be untestable.
    rng = np.random.default_rng(1)
    measurement, command = bytes(handmade_measurement()), CommandDatagram().encode()
    for _ in range(500):
        with pytest.raises(MalformedDatagram):
            MeasurementDatagram.decode(corrupt(measurement, MEASUREMENT_LAYOUT, rng))
        with pytest.raises(MalformedDatagram):
            CommandDatagram.decode(corrupt(command, COMMAND_LAYOUT, rng))


def test_frame_pose_round_trip_and_row_major_convention():
    rotation = Rotation.from_euler("xyz", [0.3, -0.7, 2.0])
    frame = pose_to_frame(np.array([0.1, 0.2, 0.3]), rotation.as_quat())
    flat = frame.ravel()
    np.testing.assert_array_equal(flat[[3, 7, 11]], [0.1, 0.2, 0.3])  # p = (c3, c7, c11)
    np.testing.assert_allclose(frame[:, :3], rotation.as_matrix(), atol=1e-15)
    position, quaternion = frame_to_pose(frame.astype(np.float32))
    # float32 rounding of the frame (relative 6e-8) bounds the error of position and quaternion.
    np.testing.assert_allclose(position, [0.1, 0.2, 0.3], atol=1e-7)
    assert abs(abs(np.dot(quaternion, rotation.as_quat())) - 1.0) < 1e-6
    with pytest.raises(ValueError, match="frame: shape"):
        frame_to_pose(np.zeros((4, 4)))


def test_wrench_order_conversion():
    np.testing.assert_array_equal(wrench_to_fri([1, 2, 3, 4, 5, 6]), [1, 2, 3, 6, 5, 4])
    np.testing.assert_array_equal(wrench_from_fri(wrench_to_fri([1, 2, 3, 4, 5, 6])), [1, 2, 3, 4, 5, 6])


def test_sequence_distance_wraps_at_65536():
    assert sequence_distance(0, 65535) == 1
    assert sequence_distance(65535, 0) == -1
    assert sequence_distance(5, 65530) == 11
    assert sequence_distance(100, 100) == 0
