"""Demonstrations from ROS 1 and ROS 2 bags written with rosbags' own writers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Rosbag1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Rosbag2Writer
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from phasemodels.io import DemonstrationFileError
from phasemodels.rosbag import load_rosbag

NANOSECONDS = 1_000_000_000
EPOCH = 1_700_000_000 * NANOSECONDS + 123_456_789  # epoch-sized stamps test the ns arithmetic
POSE_PERIOD = 10_000_000  # 100 Hz
WRENCH_PERIOD = 4_000_000  # 250 Hz
WRENCH_START = EPOCH + 51_200_000  # wrench from 51.2 ms after the first pose ...
WRENCH_STOP = EPOCH + 330_000_000  # ... to 327.2 ms (its last sample); poses run to 400 ms
NUM_POSES = 41
ANGULAR_RATE = 14.0  # rad/s about z: the kept poses turn 3.64 rad, past the half turn
# Stamps are converted from integer nanoseconds, so times are exact to float64 rounding
# of values below 1 s (~1e-16 s); interpolated wrenches of size ~10 N lose a few ulps
# each in the weight and the blend. 1e-12 is far above both and far below any misalignment
# (one wrench period changes the linear wrench by 4e-2 N).
TIME_TOLERANCE = 1e-12
WRENCH_TOLERANCE = 1e-10
CHART_TOLERANCE = 1e-12  # scipy's quaternion -> rotvec is exact to a few ulps


def pose_at(stamp: int) -> np.ndarray:
    """(x, y, z, qx, qy, qz, qw) of the synthetic tool at header stamp ``stamp`` (ns)."""
    seconds = (stamp - EPOCH) / NANOSECONDS
    quaternion = Rotation.from_rotvec([0.0, 0.0, 0.5 + ANGULAR_RATE * seconds]).as_quat()
    return np.array([0.1 + 0.2 * seconds, -0.3 * seconds, 0.5 - 0.01 * seconds**2, *quaternion])


def linear_wrench_at(stamp: int) -> np.ndarray:
    """A wrench affine in time, which linear interpolation must reproduce exactly."""
    seconds = (stamp - EPOCH) / NANOSECONDS
    return np.array([1.0, -2.0, 10.0, 0.1, 0.2, -0.3]) + seconds * np.array([10.0, 5.0, -20.0, 1.0, 0.0, 2.0])


POSE_STAMPS = EPOCH + POSE_PERIOD * np.arange(NUM_POSES)
WRENCH_STAMPS = np.arange(WRENCH_START, WRENCH_STOP + 1, WRENCH_PERIOD)


class BagBuilder:
    """Writes pose and wrench messages into a ROS 1 or ROS 2 bag."""

    def __init__(self, flavour: str):
        self.flavour = flavour
        self.store = get_typestore(Stores.ROS1_NOETIC if flavour == "ros1" else Stores.ROS2_HUMBLE)

    def header(self, stamp: int):
        types = self.store.types
        time = types["builtin_interfaces/msg/Time"](sec=stamp // NANOSECONDS, nanosec=stamp % NANOSECONDS)
        if self.flavour == "ros1":
            return types["std_msgs/msg/Header"](seq=0, stamp=time, frame_id="base")
        return types["std_msgs/msg/Header"](stamp=time, frame_id="base")

    def pose(self, stamp: int, values: np.ndarray, msgtype: str):
        types = self.store.types
        x, y, z, qx, qy, qz, qw = map(float, values)
        quaternion = types["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw)
        if msgtype == "geometry_msgs/msg/PoseStamped":
            pose = types["geometry_msgs/msg/Pose"](
                position=types["geometry_msgs/msg/Point"](x=x, y=y, z=z), orientation=quaternion
            )
            return types[msgtype](header=self.header(stamp), pose=pose)
        transform = types["geometry_msgs/msg/Transform"](
            translation=types["geometry_msgs/msg/Vector3"](x=x, y=y, z=z), rotation=quaternion
        )
        return types[msgtype](header=self.header(stamp), child_frame_id="tool", transform=transform)

    def wrench(self, stamp: int, values: np.ndarray):
        types = self.store.types
        vector = types["geometry_msgs/msg/Vector3"]
        fx, fy, fz, tx, ty, tz = map(float, values)
        wrench = types["geometry_msgs/msg/Wrench"](
            force=vector(x=fx, y=fy, z=fz), torque=vector(x=tx, y=ty, z=tz)
        )
        return types["geometry_msgs/msg/WrenchStamped"](header=self.header(stamp), wrench=wrench)

    def write(self, path: Path, topics: dict[str, tuple[str, list[tuple[int, object]]]]) -> Path:
        """Write ``{topic: (msgtype, [(receive_time_ns, message), ...])}``; return the path to read."""
        if self.flavour == "ros1":
            writer = Rosbag1Writer(path.with_suffix(".bag"))
        else:
            plugin = StoragePlugin.SQLITE3 if self.flavour == "ros2-sqlite3" else StoragePlugin.MCAP
            writer = Rosbag2Writer(path, version=9, storage_plugin=plugin)
        serialize = self.store.serialize_ros1 if self.flavour == "ros1" else self.store.serialize_cdr
        with writer:
            for topic, (msgtype, messages) in topics.items():
                connection = writer.add_connection(topic, msgtype, typestore=self.store)
                for receive_time, message in messages:
                    writer.write(connection, receive_time, serialize(message, msgtype))
        if self.flavour == "ros1":
            return path.with_suffix(".bag")
        if self.flavour == "ros2-mcap-file":
            return next(path.glob("*.mcap"))
        return path


def write_demo_bag(
    tmp_path: Path,
    flavour: str,
    pose_type: str = "geometry_msgs/msg/PoseStamped",
    wrench_at=linear_wrench_at,
    pose_stamps=POSE_STAMPS,
    wrench_stamps=WRENCH_STAMPS,
    edit_pose=None,
) -> Path:
    """A bag with /tool_pose and /ft_sensor; receive times jitter by up to 3 ms after the stamp."""
    rng = np.random.default_rng(0)
    builder = BagBuilder(flavour)
    poses = []
    for stamp in pose_stamps:
        values = pose_at(int(stamp)) if edit_pose is None else edit_pose(int(stamp), pose_at(int(stamp)))
        receive_time = int(stamp) + int(rng.integers(0, 3_000_000))
        poses.append((receive_time, builder.pose(int(stamp), values, pose_type)))
    wrenches = [
        (int(stamp) + int(rng.integers(0, 3_000_000)), builder.wrench(int(stamp), wrench_at(int(stamp))))
        for stamp in wrench_stamps
    ]
    topics = {"/tool_pose": (pose_type, poses), "/ft_sensor": ("geometry_msgs/msg/WrenchStamped", wrenches)}
    return builder.write(tmp_path / "demo", topics)


def expected_alignment():
    kept = POSE_STAMPS[(POSE_STAMPS >= WRENCH_STAMPS[0]) & (POSE_STAMPS <= WRENCH_STAMPS[-1])]
    return kept, (kept - kept[0]) / NANOSECONDS


FLAVOURS = ["ros1", "ros2-sqlite3", "ros2-mcap", "ros2-mcap-file"]


@pytest.mark.parametrize("flavour", FLAVOURS)
@pytest.mark.parametrize(
    "pose_type",
    ["geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/TransformStamped"],
    ids=["pose", "transform"],
)
def test_bag_is_aligned_on_the_pose_stamps(tmp_path, flavour, pose_type):
    path = write_demo_bag(tmp_path, flavour, pose_type)
    demo = load_rosbag(path, "/tool_pose", "/ft_sensor")
    kept, time = expected_alignment()
    assert len(kept) == 27  # poses at 60 .. 320 ms: the span where both topics exist
    assert demo.name == str(path)
    assert demo.state_names == ("x", "y", "z", "rx", "ry", "rz")
    assert demo.wrench_names == ("fx", "fy", "fz", "tx", "ty", "tz")
    np.testing.assert_allclose(demo.time, time, rtol=0, atol=TIME_TOLERANCE)
    assert demo.time[0] == 0.0
    expected_pose = np.array([pose_at(int(stamp)) for stamp in kept])
    np.testing.assert_array_equal(demo.state[:, :3], expected_pose[:, :3])
    # Chart relative to the first kept pose: rotation about z by the angle travelled,
    # continuous past pi.
    travelled = ANGULAR_RATE * time
    assert travelled[-1] > np.pi
    np.testing.assert_allclose(demo.state[:, 3:5], 0.0, atol=CHART_TOLERANCE)
    np.testing.assert_allclose(demo.state[:, 5], travelled, rtol=0, atol=CHART_TOLERANCE)
    np.testing.assert_allclose(demo.orientation_reference, expected_pose[0, 3:], atol=1e-15)
    expected_wrench = np.array([linear_wrench_at(int(stamp)) for stamp in kept])
    np.testing.assert_allclose(demo.wrench, expected_wrench, rtol=0, atol=WRENCH_TOLERANCE)


def test_wrench_is_interpolated_linearly_between_neighbours(tmp_path):
    rng = np.random.default_rng(1)
    samples = dict(zip(WRENCH_STAMPS.tolist(), rng.normal(scale=5.0, size=(len(WRENCH_STAMPS), 6))))
    path = write_demo_bag(tmp_path, "ros2-mcap", wrench_at=lambda stamp: samples[stamp])
    demo = load_rosbag(path, "/tool_pose", "/ft_sensor", torque=False)
    kept, _ = expected_alignment()
    values = np.array(list(samples.values()))
    # numpy's own interpolation is the independent oracle (on seconds from the first
    # pose, so both sides see the same well-conditioned times below 1 s).
    pose_seconds, wrench_seconds = (kept - EPOCH) / NANOSECONDS, (WRENCH_STAMPS - EPOCH) / NANOSECONDS
    expected = np.stack([np.interp(pose_seconds, wrench_seconds, values[:, j]) for j in range(3)], axis=1)
    assert demo.wrench_names == ("fx", "fy", "fz")
    np.testing.assert_allclose(demo.wrench, expected, rtol=0, atol=WRENCH_TOLERANCE)


def test_explicit_orientation_reference(tmp_path):
    path = write_demo_bag(tmp_path, "ros1")
    reference = Rotation.from_rotvec([0.0, 0.0, 0.25]).as_quat()
    demo = load_rosbag(path, "/tool_pose", "/ft_sensor", orientation_reference=reference)
    kept, time = expected_alignment()
    first_angle = 0.5 + ANGULAR_RATE * (kept[0] - EPOCH) / NANOSECONDS
    expected_angle = first_angle - 0.25 + ANGULAR_RATE * time
    np.testing.assert_allclose(demo.state[:, 5], expected_angle, rtol=0, atol=CHART_TOLERANCE)
    np.testing.assert_allclose(demo.orientation_reference, reference, atol=1e-15)  # renormalised: 1 ulp


def off_norm_quaternion(stamp, values):
    if stamp == POSE_STAMPS[10]:
        values[3:] *= 1.05
    return values


def nan_wrench_at_sixth_sample(stamp):
    return linear_wrench_at(stamp) * (np.nan if stamp == WRENCH_STAMPS[5] else 1.0)


BAD_BAGS = [
    pytest.param(
        "ros1", {}, "/pose", "/ft_sensor",
        "no pose topic '/pose'; the bag's topics are: /ft_sensor (geometry_msgs/msg/WrenchStamped), "
        "/tool_pose (geometry_msgs/msg/PoseStamped)",
        id="missing-pose-topic",
    ),
    pytest.param(
        "ros2-sqlite3", {}, "/tool_pose", "/wrench", "no wrench topic '/wrench'", id="missing-wrench-topic"
    ),
    pytest.param(
        "ros2-mcap", {}, "/ft_sensor", "/ft_sensor",
        "pose topic '/ft_sensor' carries geometry_msgs/msg/WrenchStamped; expected "
        "geometry_msgs/msg/PoseStamped or geometry_msgs/msg/TransformStamped",
        id="pose-is-a-wrench",
    ),
    pytest.param(
        "ros1", {}, "/tool_pose", "/tool_pose",
        "wrench topic '/tool_pose' carries geometry_msgs/msg/PoseStamped", id="wrench-is-a-pose",
    ),
    pytest.param(
        "ros2-mcap", dict(wrench_stamps=WRENCH_STAMPS[:4]), "/tool_pose", "/ft_sensor",
        "only 1 of 41 samples of pose topic '/tool_pose' lie within the span", id="too-few-aligned",
    ),
    pytest.param(
        "ros1", dict(wrench_stamps=WRENCH_STAMPS + NANOSECONDS), "/tool_pose", "/ft_sensor",
        "only 0 of 41 samples", id="disjoint-spans",
    ),
    pytest.param(
        "ros1", dict(edit_pose=off_norm_quaternion), "/tool_pose", "/ft_sensor",
        "message 11 (in stamp order) has a quaternion of norm 1.05", id="non-unit-quaternion",
    ),
    pytest.param(
        "ros1", dict(wrench_at=nan_wrench_at_sixth_sample), "/tool_pose", "/ft_sensor",
        "wrench topic '/ft_sensor': message 6 (in stamp order, stamped 1700000000.194656789 s) "
        "holds a non-finite value",
        id="nan-in-wrench",
    ),
    pytest.param(
        "ros2-sqlite3", dict(pose_stamps=np.sort(np.append(POSE_STAMPS, POSE_STAMPS[7]))),
        "/tool_pose", "/ft_sensor", "two messages share the header stamp 1700000000.193456789 s",
        id="repeated-stamp",
    ),
]


@pytest.mark.parametrize("flavour, arguments, pose_topic, wrench_topic, words", BAD_BAGS)
def test_bad_bag_raises_one_clear_error(tmp_path, flavour, arguments, pose_topic, wrench_topic, words):
    path = write_demo_bag(tmp_path, flavour, **arguments)
    with pytest.raises(DemonstrationFileError) as caught:
        load_rosbag(path, pose_topic, wrench_topic)
    message = str(caught.value)
    assert message.startswith(str(path)), message
    assert words in message, message


def garbage_bag(tmp_path: Path) -> Path:
    path = tmp_path / "junk.bag"
    path.write_bytes(b"not a bag")
    return path


@pytest.mark.parametrize(
    "make_path, words",
    [
        (lambda tmp_path: tmp_path / "absent.bag", "bag does not exist"),
        (lambda tmp_path: tmp_path, "cannot read the bag"),  # a directory without metadata.yaml
        (garbage_bag, "cannot read the bag"),
    ],
    ids=["missing", "not-a-bag-directory", "garbage-file"],
)
def test_unreadable_bag_is_named(tmp_path, make_path, words):
    path = make_path(tmp_path)
    with pytest.raises(DemonstrationFileError, match=words) as caught:
        load_rosbag(path, "/tool_pose", "/ft_sensor")
    assert str(caught.value).startswith(str(path))
    assert caught.value.__cause__ is None


def _storage_file(path: Path) -> Path:
    """The file of a bag holding its messages (a ROS 2 bag directory's .db3 or .mcap)."""
    return path if path.is_file() else next(p for p in path.iterdir() if p.suffix in (".db3", ".mcap"))


@pytest.mark.parametrize("flavour", FLAVOURS)
@pytest.mark.parametrize("damage", ["truncated-10%", "truncated-50%", "truncated-90%", "scrambled-middle"])
def test_damaged_bag_reads_or_names_the_file(tmp_path, flavour, damage):
    """Hostile bytes in a real bag: either a demonstration or one DemonstrationFileError naming the bag."""
    path = write_demo_bag(tmp_path, flavour)
    storage = _storage_file(path)
    data = bytearray(storage.read_bytes())
    if damage.startswith("truncated"):
        data = data[: len(data) * int(damage.split("-")[1].rstrip("%")) // 100]
    else:
        middle = len(data) // 2
        data[middle : middle + 256] = np.random.default_rng(0).integers(0, 256, 256, dtype=np.uint8).tobytes()
    storage.write_bytes(bytes(data))
    try:
        demo = load_rosbag(path, "/tool_pose", "/ft_sensor")
    except DemonstrationFileError as error:
        assert str(error).startswith(str(path)) and error.__cause__ is None, error
        assert "\n" not in str(error)
    else:
        assert demo.num_samples >= 3


@pytest.mark.parametrize("content", [b"\x80\x81\xfe garbage", b"rosbag2_bagfile_information: [unclosed", b""],
                         ids=["not-utf-8", "bad-yaml", "empty"])
def test_bag_directory_with_garbage_metadata_is_named(tmp_path, content):
    (tmp_path / "metadata.yaml").write_bytes(content)
    with pytest.raises(DemonstrationFileError, match="cannot read the bag") as caught:
        load_rosbag(tmp_path, "/tool_pose", "/ft_sensor")
    assert str(caught.value).startswith(str(tmp_path))
