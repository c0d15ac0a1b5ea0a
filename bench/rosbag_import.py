"""ROS bag import time: an hour of synthetic UWB + IMU + ground truth in a ROS 1 bag.

    python bench/rosbag_import.py [--minutes 60] [--quick]

Writes a ROS 1 bag to a temporary folder (one tag ranging 4 anchors round-robin, one range per
``uwb_msgs/UwbRange`` message at 36 Hz in all; ``sensor_msgs/Imu`` at 200 Hz;
``geometry_msgs/PoseStamped`` ground truth at 50 Hz), then times ``nrio-import rosbag`` on it
(the shipped ``uwb_range`` mapping): reading and converting the bag, and writing the gzipped
sequence directory (and, for comparison, plain CSVs). Writing the bag is not timed. Target: an
hour imports in under a minute.
``--quick`` imports two minutes and writes nothing to results.md.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import machine, update_section  # noqa: E402

from nrio.data.folder import write_sequence  # noqa: E402
from nrio.data.importers import rosbag as rb  # noqa: E402

RANGE_HZ, IMU_HZ, GT_HZ = 36.0, 200.0, 50.0
ANCHORS = np.array([[0.0, 0.0, 2.0], [10.0, 0.0, 2.5], [10.0, 8.0, 2.0], [0.0, 8.0, 3.0]])
T0_NS = 1_700_000_000 * 10**9


def write_bag(path: Path, seconds: float, seed: int = 0) -> dict[str, int]:
    """The synthetic bag at ``path``; returns the number of messages per topic."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    for name, text in rb.load_mapping("uwb_range")[0]["msg_types"].items():
        ts.register(get_types_from_msg(text, name))
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    Point, Quat, Vec = (
        T["geometry_msgs/msg/Point"],
        T["geometry_msgs/msg/Quaternion"],
        T["geometry_msgs/msg/Vector3"],
    )
    Pose, PoseStamped = T["geometry_msgs/msg/Pose"], T["geometry_msgs/msg/PoseStamped"]
    Imu, Range = T["sensor_msgs/msg/Imu"], T["uwb_msgs/msg/UwbRange"]
    rng = np.random.default_rng(seed)

    def position(t):  # a 4 m circle at 1.2 m height, one lap a minute
        w = 2 * np.pi / 60.0
        return np.stack([5 + 4 * np.cos(w * t), 4 + 4 * np.sin(w * t), 1.2 + 0 * t], -1)

    def header(ns, frame):
        return Header(seq=0, stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame)

    streams = []  # (bag ns, topic, type, message)
    k = np.arange(int(seconds * RANGE_HZ))
    t = k / RANGE_HZ
    d = np.linalg.norm(position(t) - ANCHORS[k % 4], axis=1) + 0.05 * rng.standard_normal(len(k))
    for kk, tt, dd in zip(k, t, d, strict=True):
        ns = T0_NS + round(tt * 1e9)
        a = ANCHORS[kk % 4]
        msg = Range(
            header=header(ns, "uwb"),
            tag_id="0",
            anchor_id=f"A{kk % 4}",
            range=float(dd),
            anchor_position=Point(x=a[0], y=a[1], z=a[2]),
        )
        streams.append((ns + 500_000, "/uwb/range", "uwb_msgs/msg/UwbRange", msg))
    z9 = np.zeros(9)
    t = np.arange(int(seconds * IMU_HZ)) / IMU_HZ
    noise = 0.01 * rng.standard_normal((len(t), 6))
    for tt, n in zip(t, noise, strict=True):
        ns = T0_NS + round(tt * 1e9)
        msg = Imu(
            header=header(ns, "imu"),
            orientation=Quat(x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=z9,
            angular_velocity=Vec(x=n[3], y=n[4], z=2 * np.pi / 60.0 + n[5]),
            angular_velocity_covariance=z9,
            linear_acceleration=Vec(x=n[0], y=-0.44 + n[1], z=9.81 + n[2]),
            linear_acceleration_covariance=z9,
        )
        streams.append((ns + 200_000, "/imu/data", "sensor_msgs/msg/Imu", msg))
    t = np.arange(int(seconds * GT_HZ) + 1) / GT_HZ
    p = position(t)
    yaw = 2 * np.pi / 60.0 * t + np.pi / 2
    for tt, pp, y in zip(t, p, yaw, strict=True):
        ns = T0_NS + round(tt * 1e9) - 10_000_000  # starts before the first range
        pose = Pose(
            position=Point(x=pp[0], y=pp[1], z=pp[2]),
            orientation=Quat(x=0.0, y=0.0, z=float(np.sin(y / 2)), w=float(np.cos(y / 2))),
        )
        msg = PoseStamped(header=header(ns, "map"), pose=pose)
        streams.append((ns + 1_000_000, "/ground_truth/pose", "geometry_msgs/msg/PoseStamped", msg))
    streams.sort(key=lambda s: s[0])
    counts: dict[str, int] = {}
    with Writer(path) as w:
        conns = {}
        for ns, topic, msgtype, msg in streams:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], ns, ts.serialize_ros1(msg, msgtype))
            counts[topic] = counts.get(topic, 0) + 1
    return counts


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--quick", action="store_true", help="two minutes, nothing written")
    args = ap.parse_args()
    minutes = 2.0 if args.quick else args.minutes
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / "synthetic.bag"
        t0 = time.perf_counter()
        counts = write_bag(bag, minutes * 60.0)
        t_write_bag = time.perf_counter() - t0
        size_mb = bag.stat().st_size / 2**20
        n_msgs = sum(counts.values())
        print(f"wrote {bag.name}: {n_msgs:,} messages, {size_mb:.0f} MiB in {t_write_bag:.1f} s")
        load = os.getloadavg()[0]
        t0 = time.perf_counter()
        seq, report = rb.load_bag_report(
            bag, {**rb.load_mapping("uwb_range")[0], "groundtruth": "/ground_truth/pose"}
        )
        t_read = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_sequence(seq, Path(tmp) / "out" / "synthetic", compress=True)
        t_out = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_sequence(seq, Path(tmp) / "plain" / "synthetic", compress=False)
        t_plain = time.perf_counter() - t0
    total = t_read + t_out
    print(report.summary())
    print(
        f"import: {total:.1f} s ({t_read:.1f} s reading the bag, {t_out:.1f} s writing the "
        f"gzipped CSVs); {n_msgs / t_read:,.0f} messages/s read; with --no-compress "
        f"{t_read + t_plain:.1f} s ({t_plain:.1f} s writing plain CSVs)"
    )
    if args.quick:
        return
    body = [
        f"`python bench/rosbag_import.py --minutes {minutes:g}`: a synthetic ROS 1 bag of "
        f"{minutes:g} min ({n_msgs:,} messages, {size_mb:.0f} MiB: one tag ranging 4 anchors "
        f"round-robin at {RANGE_HZ:g} Hz, IMU at {IMU_HZ:g} Hz, PoseStamped ground truth at "
        f"{GT_HZ:g} Hz) imported with the `uwb_range` mapping. Machine: {machine()}; load "
        f"average {load:.1f} when it ran.",
        "",
        "| bag | messages | read + convert [s] | messages/s read | write .csv.gz [s] "
        "| import total [s] | write .csv (--no-compress) [s] | import total, --no-compress [s] "
        "| target |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---|",
        f"| {minutes:g} min | {n_msgs:,} | {t_read:.1f} | {n_msgs / t_read:,.0f} | {t_out:.1f} "
        f"| {total:.1f} | {t_plain:.1f} | {t_read + t_plain:.1f} | < 60 s per hour |",
    ]
    print(f"written to {update_section('ROS bag import', chr(10).join(body))}")


if __name__ == "__main__":
    main()
