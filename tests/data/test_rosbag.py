"""The ROS bag importer on tiny ROS 1 and ROS 2 bags written with rosbags' writers."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("rosbags")

from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_types_from_msg, get_typestore  # noqa: E402

from nrio.cli.import_ import main as import_main  # noqa: E402
from nrio.data.errors import DataFormatError  # noqa: E402
from nrio.data.folder import read_sequence  # noqa: E402
from nrio.data.importers import rosbag as rb  # noqa: E402

T0 = 1_700_000_000 * 10**9  # ns: the bags' clock starts at an epoch time
ANCHORS = {
    "A0": [0.0, 0.0, 2.0],
    "A1": [6.0, 0.0, 2.5],
    "A2": [6.0, 5.0, 2.0],
    "A3": [0.0, 5.0, 3.0],
}


# ------------------------------------------------------------------------- bag writing
def typestore(ros2: bool, *mappings: str):
    """The standard types plus the custom types of the shipped ``mappings``."""
    ts = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    typs = {}
    for m in mappings:
        for name, text in rb.load_mapping(m)[0]["msg_types"].items():
            typs.update(get_types_from_msg(text, name))
    ts.register(typs)
    return ts


class Bag:
    """Messages collected per topic, then written as a ROS 1 or ROS 2 bag."""

    def __init__(self, ts, ros2: bool):
        self.ts, self.ros2 = ts, ros2
        self.msgs: list[tuple[int, str, str, object]] = []

    def T(self, name):
        return self.ts.types[name]

    def header(self, ns: int, frame: str = "map"):
        stamp = self.T("builtin_interfaces/msg/Time")(sec=ns // 10**9, nanosec=ns % 10**9)
        kw = {} if self.ros2 else {"seq": 0}
        return self.T("std_msgs/msg/Header")(stamp=stamp, frame_id=frame, **kw)

    def point(self, xyz):
        return self.T("geometry_msgs/msg/Point")(*map(float, xyz))

    def quat(self, q):
        return self.T("geometry_msgs/msg/Quaternion")(*map(float, q))

    def add(self, topic: str, msgtype: str, ns: int, msg) -> None:
        self.msgs.append((ns, topic, msgtype, msg))

    def imu(self, topic: str, ns: int, acc, gyro, bag_ns: int | None = None) -> None:
        V = self.T("geometry_msgs/msg/Vector3")
        msg = self.T("sensor_msgs/msg/Imu")(
            header=self.header(ns, "imu"),
            orientation=self.quat([0, 0, 0, 1]),
            orientation_covariance=np.zeros(9),
            angular_velocity=V(*gyro),
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=V(*acc),
            linear_acceleration_covariance=np.zeros(9),
        )
        self.add(topic, "sensor_msgs/msg/Imu", ns if bag_ns is None else bag_ns, msg)

    def pose(self, topic: str, ns: int, xyz, q) -> None:
        pose = self.T("geometry_msgs/msg/Pose")(position=self.point(xyz), orientation=self.quat(q))
        msg = self.T("geometry_msgs/msg/PoseStamped")(header=self.header(ns), pose=pose)
        self.add(topic, "geometry_msgs/msg/PoseStamped", ns, msg)

    def odometry(self, topic: str, ns: int, xyz, q) -> None:
        T = self.T
        V = T("geometry_msgs/msg/Vector3")
        pose = T("geometry_msgs/msg/Pose")(position=self.point(xyz), orientation=self.quat(q))
        msg = T("nav_msgs/msg/Odometry")(
            header=self.header(ns),
            child_frame_id="base_link",
            pose=T("geometry_msgs/msg/PoseWithCovariance")(pose=pose, covariance=np.zeros(36)),
            twist=T("geometry_msgs/msg/TwistWithCovariance")(
                twist=T("geometry_msgs/msg/Twist")(linear=V(0, 0, 0), angular=V(0, 0, 0)),
                covariance=np.zeros(36),
            ),
        )
        self.add(topic, "nav_msgs/msg/Odometry", ns, msg)

    def write(self, path: Path, storage=StoragePlugin.SQLITE3) -> Path:
        topics = {}
        for _, topic, msgtype, _ in self.msgs:
            topics.setdefault(topic, msgtype)
        if self.ros2:
            w = Writer2(path, version=9, storage_plugin=storage)
            ser = self.ts.serialize_cdr
        else:
            w = Writer1(path)
            ser = self.ts.serialize_ros1
        with w:
            conns = {t: w.add_connection(t, m, typestore=self.ts) for t, m in topics.items()}
            for ns, topic, msgtype, msg in sorted(self.msgs, key=lambda m: m[0]):
                w.write(conns[topic], ns, ser(msg, msgtype))
        return path


def ns_of(seconds: float) -> int:
    return T0 + round(seconds * 10**9)


def rel(ns, origin: int) -> np.ndarray:
    return (np.asarray(ns, dtype=np.int64) - origin) / 10**9


def imu_and_truth(bag: Bag, t_end: float, gt: str = "pose") -> dict:
    """IMU at 200 Hz and ground truth at 50 Hz over [0, t_end] s; the expected values."""
    imu_ns = [ns_of(k * 0.005) for k in range(int(t_end / 0.005) + 1)]
    imu = np.array([[0.1 * k, -0.2, 9.81, 0.01, 0.02 * k, -0.03] for k in range(len(imu_ns))])
    for ns, row in zip(imu_ns, imu, strict=True):
        bag.imu("/imu/data", ns, row[:3], row[3:])
    gt_ns = [ns_of(k * 0.02) for k in range(int(t_end / 0.02) + 1)]
    c, s = np.cos(0.1), np.sin(0.1)
    poses = np.array([[0.5 * k, 1.0, 1.5, 0.0, 0.0, s, c] for k in range(len(gt_ns))])
    for ns, p in zip(gt_ns, poses, strict=True):
        (bag.pose if gt == "pose" else bag.odometry)("/truth", ns, p[:3], p[3:])
    return {"imu_ns": imu_ns, "imu": imu, "gt_ns": gt_ns, "gt": poses}


# ------------------------------------------------------------------------------- tests
def test_per_range_ros1_with_imu_and_pose_ground_truth(tmp_path, caplog):
    bag = Bag(typestore(False, "uwb_range"), ros2=False)
    Range = bag.T("uwb_msgs/msg/UwbRange")
    ids = list(ANCHORS)
    expect = []  # (ns, anchor, range) of the valid ranges
    values = {3: 0.0, 7: float("nan"), 9: -1.0}  # invalid ranges, dropped
    for k in range(24):  # round robin at 40 Hz over 0.575 s
        a = ids[k % 4]
        ns = ns_of(0.01 + 0.025 * k)
        r = values.get(k, 2.0 + 0.125 * k)
        pos = ANCHORS[a] if k != 4 else [99.0, 99.0, 99.0]  # one outlying report: the median
        msg = Range(
            header=bag.header(ns), tag_id="7", anchor_id=a, range=r, anchor_position=bag.point(pos)
        )
        bag.add("/uwb/range", "uwb_msgs/msg/UwbRange", ns + 1_000_000, msg)  # bag time: +1 ms
        if k not in values:
            expect.append((ns, a, r))
    truth = imu_and_truth(bag, 0.6)
    path = bag.write(tmp_path / "walk.bag")

    with caplog.at_level(logging.INFO, logger="nrio.data"):
        out = rb.import_dataset(path, tmp_path / "out", mapping="uwb_range", groundtruth="/truth")
    assert out == [tmp_path / "out" / "walk"]
    log = caplog.text
    assert "dropped 3 of 24 rows" in log and "zero range" in log and "negative range" in log
    seq = read_sequence(out[0], cache=False)

    origin = truth["imu_ns"][0]
    assert seq.tag_ids == ["7"] and seq.anchor_ids == ids
    np.testing.assert_array_equal(seq.tags_b, [[0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(seq.anchors_w, [ANCHORS[a] for a in ids])
    np.testing.assert_array_equal(seq.t, rel([e[0] for e in expect], origin))  # header stamps
    assert seq.mask.sum() == len(expect) == seq.num_steps  # one range per step
    for k, (_, a, r) in enumerate(expect):
        assert seq.mask[k, 0].tolist() == [b == a for b in ids]
        assert seq.ranges[k, 0, ids.index(a)] == r
    np.testing.assert_array_equal(seq.imu_t, rel(truth["imu_ns"], origin))
    np.testing.assert_array_equal(seq.imu, truth["imu"])
    np.testing.assert_array_equal(seq.gt_t, rel(truth["gt_ns"], origin))
    np.testing.assert_array_equal(seq.gt, truth["gt"])
    assert seq.meta.extra["time_origin_ns"] == origin
    assert seq.meta.extra["source"] == "ROS bag walk.bag"


@pytest.mark.parametrize(
    "storage", [StoragePlugin.SQLITE3, StoragePlugin.MCAP], ids=["sqlite3", "mcap"]
)
def test_array_ros2_with_odometry_and_partial_ground_truth(tmp_path, storage, caplog):
    bag = Bag(typestore(True, "uwb_range_array"), ros2=True)
    Arr = bag.T("uwb_msgs/msg/UwbRangeArray")
    rounds = []
    for k in range(12):  # rounds at 10 Hz over 1.1 s; the ground truth ends at 1.0 s
        ns = ns_of(0.05 + 0.1 * k)
        ids = ["A0", "A1", "A2"] if k % 2 else ["A3", "A1"]
        d = np.array([3.0 + 0.5 * j + 0.25 * k for j in range(len(ids))])
        if k == 5:
            d[1] = np.inf  # dropped
        msg = Arr(
            header=bag.header(ns),
            tag_id="0",
            anchor_ids=ids,
            distances=d,
            anchor_positions=[bag.point(ANCHORS[a]) for a in ids],
        )
        bag.add("/uwb/ranges", "uwb_msgs/msg/UwbRangeArray", ns, msg)
        rounds.append((ns, ids, d))
    truth = imu_and_truth(bag, 1.0, gt="odometry")
    path = bag.write(tmp_path / "flight", storage=storage)
    mapping = {
        **rb.load_mapping("uwb_range_array")[0],
        "groundtruth": {"topic": "/truth"},
        "meta": {"planar": False, "body_side": "below"},
    }

    with caplog.at_level(logging.INFO, logger="nrio.data"):
        seq = read_sequence(
            rb.import_dataset(path, tmp_path / "out", mapping=mapping, compress=False)[0],
            cache=False,
        )
    # ranges beyond the ground truth stay (not scored, not trained on), counted by the report
    assert "2 range step(s) outside the ground truth" in caplog.text
    assert "non-finite range" in caplog.text
    origin = truth["imu_ns"][0]
    assert seq.anchor_ids == ["A0", "A1", "A2", "A3"] and seq.tag_ids == ["0"]
    np.testing.assert_array_equal(seq.anchors_w, [ANCHORS[a] for a in seq.anchor_ids])
    kept = rounds
    assert sum(r[0] > truth["gt_ns"][-1] for r in kept) == 2
    np.testing.assert_array_equal(seq.t, rel([r[0] for r in kept], origin))
    for k, (_, ids, d) in enumerate(kept):
        for a, v in zip(ids, d, strict=True):
            j = seq.anchor_ids.index(a)
            assert seq.mask[k, 0, j] == np.isfinite(v)
            assert seq.ranges[k, 0, j] == (v if np.isfinite(v) else 0.0)
        assert seq.mask[k, 0].sum() == np.isfinite(d).sum()
    np.testing.assert_array_equal(seq.imu, truth["imu"])
    np.testing.assert_array_equal(seq.gt_t, rel(truth["gt_ns"], origin))
    np.testing.assert_array_equal(seq.gt, truth["gt"])
    assert seq.meta.body_side == "below"


def test_nooploop_array_of_structs_bag_time_tum_and_anchors_file(tmp_path):
    bag = Bag(typestore(False, "nooploop_linktrack"), ros2=False)
    Frame = bag.T("nlink_parser/msg/LinktrackNodeframe2")
    Node = bag.T("nlink_parser/msg/LinktrackNode2")
    f3 = np.zeros(3, dtype=np.float32)
    rounds = []
    for k in range(8):
        ns = ns_of(0.1 + 0.05 * k)
        dis = [1.5 + 0.25 * k, 2.75, 0.0 if k == 2 else 4.5]  # 0: no measurement
        nodes = [Node(role=1, id=j, dis=v, fp_rssi=-80.0, rx_rssi=-78.0) for j, v in enumerate(dis)]
        msg = Frame(
            role=2,
            id=5,
            local_time=0,
            system_time=0,
            voltage=4.5,
            pos_3d=f3,
            eop_3d=f3,
            vel_3d=f3,
            angle_3d=f3,
            quaternion=np.zeros(4, dtype=np.float32),
            imu_gyro_3d=f3,
            imu_acc_3d=f3,
            nodes=nodes,
        )
        bag.add("/nlink_linktrack_nodeframe2", "nlink_parser/msg/LinktrackNodeframe2", ns, msg)
        rounds.append((ns, dis))
    V = bag.T("geometry_msgs/msg/Vector3")
    imu_ns = [ns_of(0.1 + 0.01 * k) for k in range(40)]
    for ns in imu_ns:
        bag.imu("/imu/data", ns, [0.0, 0.0, 9.81], [0.0, 0.0, 0.5])
    assert V  # the type is registered
    path = bag.write(tmp_path / "lt.bag")
    anchors = tmp_path / "anchors.csv"
    anchors.write_text("anchor_id,x,y,z\n0,0,0,1\n1,4,0,1\n2,4,3,1.5\n")
    tum = tmp_path / "gt.tum"
    tum.write_text(
        "# t x y z qx qy qz qw\n"
        + "".join(f"{1_700_000_000 + 0.025 * k:.3f} {0.1 * k} 2 1 0 0 0 1\n" for k in range(30))
    )
    code = import_main(
        [
            "rosbag",
            str(path),
            str(tmp_path / "out"),
            "--mapping",
            "nooploop_linktrack",
            "--anchors",
            str(anchors),
            "--groundtruth",
            str(tum),
        ]
    )
    assert code == 0
    seq = read_sequence(tmp_path / "out" / "lt", cache=False)
    origin = T0  # the TUM file starts first
    assert seq.anchor_ids == ["0", "1", "2"] and seq.tag_ids == ["5"]
    np.testing.assert_array_equal(seq.anchors_w, [[0, 0, 1], [4, 0, 1], [4, 3, 1.5]])
    np.testing.assert_array_equal(seq.t, rel([r[0] for r in rounds], origin))  # bag times
    for k, (_, dis) in enumerate(rounds):
        np.testing.assert_array_equal(seq.ranges[k, 0], dis)
        np.testing.assert_array_equal(seq.mask[k, 0], np.array(dis) > 0)
    np.testing.assert_array_equal(seq.imu_t, rel(imu_ns, origin))
    np.testing.assert_array_equal(seq.gt_t, rel([T0 + 25_000_000 * k for k in range(30)], T0))
    np.testing.assert_array_equal(seq.gt[:, 0], [0.1 * k for k in range(30)])


def _drop_definitions(bag_dir: Path, only: str | None = None) -> Path:
    """Delete message definitions from a ROS 2 sqlite3 bag, as in bags of older recorders."""
    import sqlite3

    db = next(bag_dir.glob("*.db3"))
    with sqlite3.connect(db) as con:
        if only is None:
            con.execute("DELETE FROM message_definitions")
        else:
            con.execute("DELETE FROM message_definitions WHERE topic_type = ?", (only,))
    return db


def test_ros2_bags_without_definitions_use_msg_types(tmp_path, caplog):
    def write(path: Path) -> Path:
        bag = Bag(typestore(True, "uwb_range"), ros2=True)
        Range = bag.T("uwb_msgs/msg/UwbRange")
        for k in range(6):
            ns = ns_of(0.1 * k)
            bag.add(
                "/uwb/range",
                "uwb_msgs/msg/UwbRange",
                ns,
                Range(
                    header=bag.header(ns),
                    tag_id="0",
                    anchor_id=f"A{k % 4}",
                    range=1.0 + k,
                    anchor_position=bag.point(ANCHORS[f"A{k % 4}"]),
                ),
            )
        for k in range(12):
            bag.imu("/imu/data", ns_of(0.05 * k), [0, 0, 9.81], [0, 0, float(k)])
        bag.imu("/imu/data", ns_of(0.05 * 11), [0, 0, 9.81], [0, 0, 99.0])  # a repeated stamp
        return bag.write(path)

    # The custom type's definition is missing: it comes from the mapping's msg_types; the
    # standard ones from the bag (read from its .db3 file alone).
    db = _drop_definitions(write(tmp_path / "partial"), only="uwb_msgs/msg/UwbRange")
    with caplog.at_level(logging.WARNING, logger="nrio.data"):
        seq = rb.load_bag(db, "uwb_range")
    assert "repeating a time" in caplog.text
    np.testing.assert_array_equal(seq.ranges[seq.mask], 1.0 + np.arange(6))
    np.testing.assert_array_equal(seq.imu[:, 5], np.arange(12.0))  # the first of the repeats
    # No definition at all: the mapping's typestore and msg_types.
    bag = _drop_definitions(write(tmp_path / "none")).parent
    seq = rb.load_bag(bag, "uwb_range")
    assert seq.name == "none" and seq.mask.sum() == 6
    mapping = {k: v for k, v in rb.load_mapping("uwb_range")[0].items() if k != "msg_types"}
    with pytest.raises(DataFormatError, match="uwb_msgs/msg/UwbRange has no definition"):
        rb.load_bag(bag, mapping)


ODD_MSG = """std_msgs/Header header
float64[] junk
string note
uint8 flag
float32[3] pos
float64 range
int16 anchor
"""


@pytest.mark.parametrize("ros2", [False, True], ids=["ros1", "ros2"])
def test_vectorised_decoding_matches_deserialization(tmp_path, ros2, monkeypatch):
    """Variable-length strings and sequences, and CDR alignment, before the fields read."""
    ts = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg(ODD_MSG, "test_msgs/msg/Odd"))
    bag = Bag(ts, ros2=ros2)
    Odd = bag.T("test_msgs/msg/Odd")
    for k in range(40):
        ns = ns_of(0.01 * k)
        msg = Odd(
            header=bag.header(ns, "f" * (k % 5)),
            junk=np.arange(k % 3, dtype=float),
            note="x" * (k % 7),
            flag=k % 2,
            pos=np.array([k, 1, 2], dtype=np.float32),
            range=0.5 + k,
            anchor=k % 5 - 2,
        )
        bag.add("/odd", "test_msgs/msg/Odd", ns, msg)
    path = bag.write(tmp_path / ("odd" if ros2 else "odd.bag"))
    mapping = {
        "ranges": [
            {"topic": "/odd", "anchor_id": "anchor", "range": "range", "anchor_position": "pos"}
        ],
        "msg_types": {"test_msgs/msg/Odd": ODD_MSG},
    }
    used = []
    columns = rb._Topic.columns

    def spy(self, *a):
        out = columns(self, *a)
        used.append(self.vectorised)
        return out

    monkeypatch.setattr(rb._Topic, "columns", spy)
    fast = rb.load_bag(path, mapping)
    monkeypatch.setattr(
        rb._FastDecoder, "decode", lambda *a: (_ for _ in ()).throw(rb._Unsupported())
    )
    slow = rb.load_bag(path, mapping)
    assert used == [True, False]
    assert fast.anchor_ids == slow.anchor_ids == ["-2", "-1", "0", "1", "2"]
    np.testing.assert_array_equal(fast.t, slow.t)
    np.testing.assert_array_equal(fast.ranges, slow.ranges)
    np.testing.assert_array_equal(fast.ranges[fast.mask], 0.5 + np.arange(40))
    np.testing.assert_array_equal(fast.anchors_w, slow.anchors_w)
    np.testing.assert_array_equal(fast.anchors_w[:, 1:], [[1, 2]] * 5)


# ------------------------------------------------------------------------------ errors
@pytest.fixture(scope="module")
def small_bag(tmp_path_factory) -> Path:
    bag = Bag(typestore(False, "uwb_range"), ros2=False)
    Range = bag.T("uwb_msgs/msg/UwbRange")
    for k in range(4):
        ns = ns_of(0.1 * k)
        bag.add(
            "/uwb/range",
            "uwb_msgs/msg/UwbRange",
            ns,
            Range(
                header=bag.header(ns),
                tag_id="0",
                anchor_id=f"A{k}",
                range=2.0,
                anchor_position=bag.point(ANCHORS[f"A{k}"]),
            ),
        )
        bag.imu("/imu/data", ns, [0, 0, 9.81], [0, 0, 0])
    return bag.write(tmp_path_factory.mktemp("bags") / "small.bag")


def _mapping(**over) -> dict:
    m = yaml.safe_load(Path(rb.MAPPINGS_DIR / "uwb_range.yaml").read_text())
    m.update(over)
    return m


def test_error_missing_topic_lists_the_bags_topics(small_bag):
    with pytest.raises(DataFormatError) as e:
        rb.load_bag(small_bag, _mapping(imu="/imu/missing"))
    msg = str(e.value)
    assert "'/imu/missing' is not in the bag" in msg and "/uwb/range" in msg
    assert "/imu/data" in msg and str(small_bag) in msg


def test_error_bad_field_path_names_path_and_type(small_bag):
    src = {**_mapping()["ranges"][0], "range": "distance"}
    with pytest.raises(DataFormatError, match=r"'distance'.*uwb_msgs/msg/UwbRange"):
        rb.load_bag(small_bag, _mapping(ranges=[src]))
    src = {**_mapping()["ranges"][0], "anchor_position": "anchor_position.q"}
    with pytest.raises(DataFormatError, match=r"geometry_msgs/msg/Point has no field 'q'"):
        rb.load_bag(small_bag, _mapping(ranges=[src]))


def test_error_anchors_without_positions(small_bag, tmp_path):
    src = {k: v for k, v in _mapping()["ranges"][0].items() if k != "anchor_position"}
    with pytest.raises(DataFormatError, match=r"\['A0', 'A1', 'A2', 'A3'\] have no position"):
        rb.load_bag(small_bag, _mapping(ranges=[src]))
    with pytest.raises(DataFormatError, match=r"\['A3'\].*no position in the given anchors"):
        rb.load_bag(
            small_bag, _mapping(ranges=[src], anchors={a: ANCHORS[a] for a in ["A0", "A1", "A2"]})
        )
    seq = rb.load_bag(small_bag, _mapping(ranges=[src], anchors=ANCHORS))
    assert seq.num_anchors == 4 and seq.mask.sum() == 4


def test_error_mapping_and_cli(small_bag, tmp_path, capsys):
    with pytest.raises(DataFormatError, match="unknown key"):
        rb.load_bag(small_bag, _mapping(range=[]))
    with pytest.raises(DataFormatError, match="shipped"):
        rb.load_bag(small_bag, "no_such_mapping")
    assert (
        import_main(["rosbag", str(tmp_path / "none.bag"), str(tmp_path), "--mapping", "uwb_range"])
        == 2
    )
    assert "bag not found" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        import_main(["rosbag", str(small_bag), str(tmp_path)])  # no --mapping
    with pytest.raises(SystemExit):
        import_main(["planar-cuhksz", str(tmp_path), str(tmp_path), "--mapping", "uwb_range"])


def test_shipped_mappings_parse():
    assert rb.shipped_mappings() == ["nooploop_linktrack", "uwb_range", "uwb_range_array"]
    for name in rb.shipped_mappings():
        m, path = rb.load_mapping(name)
        assert path.read_text().startswith("#")  # documented at the top
        typestore(True, name)
        typestore(False, name)
