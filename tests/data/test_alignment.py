"""meta.yaml's clock offsets and IMU mounting, and the load report's checks of them."""

import dataclasses
import logging
import re

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from nrio.data.errors import DataFormatError
from nrio.data.folder import read_sequence_report, write_sequence
from nrio.data.synthetic import make_sequence
from nrio.geometry.poses import interpolate_poses

FLIP_X = [1.0, 0.0, 0.0, 0.0]  # 180 deg about x: an IMU mounted upside down


def with_imu(seq, rate: float = 100.0):
    """``seq`` with an ideal IMU: the specific force of gravity alone (slow motion) in B."""
    t = np.linspace(seq.gt_t[0], seq.gt_t[-1], int((seq.gt_t[-1] - seq.gt_t[0]) * rate) + 1)
    att = Rotation.from_quat(interpolate_poses(seq.gt_t, seq.gt, t)[:, 3:])
    f_b = att.inv().apply(np.tile([0.0, 0.0, 9.81], (len(t), 1)))
    return dataclasses.replace(seq, imu_t=t, imu=np.concatenate([f_b, np.zeros_like(f_b)], 1))


def write(seq, d, **meta):
    write_sequence(seq, d)
    m = yaml.safe_load((d / "meta.yaml").read_text())
    (d / "meta.yaml").write_text(yaml.safe_dump({**m, **meta}))
    return d


def test_gt_time_offset_is_applied_and_an_offset_is_estimated(tmp_path, caplog):
    seq = make_sequence(T=250, noise=0.01)  # 25 s
    late = dataclasses.replace(seq, gt_t=seq.gt_t - 0.3)  # the ground truth's clock 0.3 s behind
    _, report = read_sequence_report(write(late, tmp_path / "raw"), cache=False)
    assert report.clock_offset_s == pytest.approx(0.3, abs=0.02)
    assert any(re.search(r"set gt_time_offset: 0\.(29|30|31)", w) for w in report.warnings)
    fixed, report = read_sequence_report(
        write(late, tmp_path / "fixed", gt_time_offset=0.3), cache=False
    )
    np.testing.assert_allclose(fixed.gt_t, seq.gt_t, atol=1e-9)
    assert report.applied == {"gt_time_offset": 0.3}
    assert abs(report.clock_offset_s) < 0.02
    assert not any("clock offset" in w for w in report.warnings)
    assert "gt_time_offset" not in fixed.meta.extra  # applied, not carried


def test_imu_time_offset_is_applied(tmp_path):
    seq = with_imu(make_sequence(T=30))
    loaded, _ = read_sequence_report(write(seq, tmp_path / "s", imu_time_offset=-0.05), cache=False)
    np.testing.assert_allclose(loaded.imu_t, seq.imu_t - 0.05)


def test_imu_mounted_upside_down_is_warned_about_and_rotated_on_load(tmp_path):
    seq = with_imu(make_sequence(T=100))
    flip = Rotation.from_quat(FLIP_X)
    upside = dataclasses.replace(
        seq, imu=np.concatenate([flip.inv().apply(seq.imu[:, :3]), seq.imu[:, 3:]], 1)
    )
    assert upside.imu[0, 2] < -9  # reads -9.8 on z at rest
    _, report = read_sequence_report(write(upside, tmp_path / "raw"), cache=False)
    assert report.gravity_tilt_deg > 170
    assert any("imu_rotation" in w for w in report.warnings)
    fixed, report = read_sequence_report(
        write(upside, tmp_path / "fixed", imu_rotation=FLIP_X), cache=False
    )
    np.testing.assert_allclose(fixed.imu, seq.imu, atol=1e-9)
    assert report.gravity_tilt_deg < 1 and not report.warnings
    _, report = read_sequence_report(write(seq, tmp_path / "ok"), cache=False)
    assert report.gravity_tilt_deg < 1


@pytest.mark.parametrize(
    "meta, key",
    [
        ({"gt_time_offset": "0.2 s"}, "gt_time_offset"),
        ({"imu_time_offset": True}, "imu_time_offset"),
        ({"imu_rotation": [0, 0, 1]}, "imu_rotation"),
        ({"imu_rotation": [0, 0, 2, 0]}, "imu_rotation"),
    ],
)
def test_bad_corrections_are_named(tmp_path, meta, key):
    d = write(make_sequence(T=5), tmp_path / "s", **meta)
    with pytest.raises(DataFormatError, match=key) as e:
        read_sequence_report(d, cache=False)
    assert e.value.path.endswith("meta.yaml")


def test_warnings_reach_the_log(tmp_path, caplog):
    seq = make_sequence(T=250, noise=0.01)
    d = write(dataclasses.replace(seq, gt_t=seq.gt_t + 0.2), tmp_path / "s")
    from nrio.data.folder import read_sequence

    with caplog.at_level(logging.WARNING, logger="nrio.data"):
        read_sequence(d, cache=False)
    assert re.search(r"set gt_time_offset: -0\.(19|20|21)", caplog.text)
