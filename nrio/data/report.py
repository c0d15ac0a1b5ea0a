"""The data report of one load: what was read, what was dropped and why, what looks odd.

`read_sequence` (and the importers) fill a `DataReport` and log it when a sequence is loaded:
one INFO line with the counts, and one WARNING line per problem (dropped measurements, IMU gaps
or rate changes, IMU not covering the range steps). Dropping is never silent: every dropped
row is counted under its reason here. The report survives the binary cache, so a cached load
prints the same report as the first one.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field

import numpy as np

from nrio.data.errors import plain
from nrio.geometry.nominal import anchor_plane

log = logging.getLogger("nrio.data")

IMU_GAP_FACTOR = 3.0  # an IMU interval longer than this many median intervals is a gap
IMU_RATE_BLOCK = 100  # samples per block when looking for rate changes
IMU_RATE_TOL = 0.1  # a block whose median rate differs by more than 10 % is a rate change
CLOCK_WARN_S = 0.05  # s: a ground-truth clock offset above this is warned about
GRAVITY_WARN_DEG = 10.0  # deg: an IMU gravity direction further off "up" is warned about


@dataclass
class DataReport:
    """Counts of one sequence load.

    Attributes:
        source: the sequence directory (or original file for an importer).
        range_rows: range rows (measurements) in the file.
        measurements: measurements kept.
        steps: range steps kept.
        dropped: reason -> number of rows dropped for it.
        first_line: reason -> file line (header = 1) of its first dropped row.
        imu_samples, imu_rate_hz, imu_gaps, imu_max_gap_s, imu_rates_hz: IMU statistics
            (``imu_rates_hz`` lists the distinct block rates when the rate changes).
        gt_samples: ground-truth samples (0: none; fine for prediction, an error for training).
        steps_outside_gt: range steps outside the ground truth's time span (not scored, not
            trained on).
        step_fill: the median share of the tag-anchor pairs in range that a step holds
            (`nrio.data.steps.step_fill`): below 0.5 the ranges look asynchronous.
        pair_rate_hz: the median rate of one tag-anchor pair's ranges.
        clock_offset_s: the shift of the ground truth's times that best explains the ranges
            (`nrio.data.alignment.estimate_gt_time_offset`), on top of any applied one.
        gravity_tilt_deg: the angle between up and the IMU's mean specific force in W.
        applied: the meta.yaml corrections applied on load (time offsets, IMU rotation).
        warnings: one line per problem found.
    """

    source: str = ""
    range_rows: int = 0
    measurements: int = 0
    steps: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    first_line: dict[str, int] = field(default_factory=dict)
    imu_samples: int = 0
    imu_rate_hz: float | None = None
    imu_gaps: int = 0
    imu_max_gap_s: float = 0.0
    imu_rates_hz: list[float] = field(default_factory=list)
    gt_samples: int = 0
    steps_outside_gt: int = 0
    step_fill: float = 1.0
    pair_rate_hz: float | None = None
    clock_offset_s: float | None = None
    gravity_tilt_deg: float | None = None
    applied: dict[str, object] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    # ----------------------------------------------------------------- filling
    def drop(self, reason: str, bad: np.ndarray, line_offset: int = 2) -> None:
        """Count the True rows of ``bad`` as dropped for ``reason``."""
        n = int(np.count_nonzero(bad))
        if n == 0:
            return
        self.dropped[reason] = self.dropped.get(reason, 0) + n
        self.first_line.setdefault(reason, int(np.argmax(bad)) + line_offset)

    @property
    def num_dropped(self) -> int:
        return sum(self.dropped.values())

    def check_imu(self, imu_t: np.ndarray, steps_t: np.ndarray | None = None) -> None:
        """IMU rate, gaps and rate changes (reported, never altered: the data stay as recorded)."""
        self.imu_samples = len(imu_t)
        if len(imu_t) < 2:
            self.warnings.append(f"IMU has {len(imu_t)} sample(s): no rate")
            return
        dt = np.diff(imu_t)
        med = float(np.median(dt))
        self.imu_rate_hz = 1.0 / med
        gaps = dt > IMU_GAP_FACTOR * med
        self.imu_gaps = int(gaps.sum())
        self.imu_max_gap_s = float(dt.max())
        if self.imu_gaps:
            i = int(np.argmax(dt))
            self.warnings.append(
                f"IMU has {self.imu_gaps} gap(s) longer than {IMU_GAP_FACTOR:g}x its median "
                f"interval {med * 1e3:.3g} ms; the longest is {dt[i]:.3g} s after "
                f"t={plain(imu_t[i])}"
            )
        n = len(dt) // IMU_RATE_BLOCK
        if n >= 2:
            blocks = 1.0 / np.median(dt[: n * IMU_RATE_BLOCK].reshape(n, IMU_RATE_BLOCK), axis=1)
            off = np.abs(blocks * med - 1.0) > IMU_RATE_TOL
            if off.any():
                rates = np.unique(np.round(blocks, 1))
                self.imu_rates_hz = [float(r) for r in rates]
                first = int(np.argmax(off)) * IMU_RATE_BLOCK
                self.warnings.append(
                    f"IMU rate changes: {len(rates)} distinct rates {self.imu_rates_hz} Hz "
                    f"(median {self.imu_rate_hz:.4g} Hz), first change near t={plain(imu_t[first])}"
                )
        if steps_t is not None and len(steps_t):
            if imu_t[0] > steps_t[0] or imu_t[-1] < steps_t[-1]:
                self.warnings.append(
                    f"IMU [{plain(imu_t[0])}, {plain(imu_t[-1])}] s does not cover the range steps "
                    f"[{plain(steps_t[0])}, {plain(steps_t[-1])}] s"
                )

    def check_steps(self, t: np.ndarray, mask: np.ndarray) -> None:
        """How full the steps are (`step_fill`) and the median per-pair range rate."""
        from nrio.data.steps import step_fill

        self.step_fill = step_fill(t, mask)
        flat = mask.reshape(len(t), -1)
        rates = []
        for col in flat.T:
            k = np.flatnonzero(col)
            if len(k) >= 2 and t[k[-1]] > t[k[0]]:
                rates.append((len(k) - 1) / (t[k[-1]] - t[k[0]]))
        self.pair_rate_hz = float(np.median(rates)) if rates else None

    def check_alignment(self, seq) -> None:
        """Warn when the ranges fit a shifted ground-truth clock clearly better
        (> `CLOCK_WARN_S`), or when the IMU's gravity disagrees with the ground truth's
        attitude (> `GRAVITY_WARN_DEG`)."""
        from nrio.data.alignment import MIN_GAIN, estimate_gt_time_offset, gravity_tilt_deg

        est = estimate_gt_time_offset(seq)
        if est is not None:
            offset, best, at_zero = est
            self.clock_offset_s = offset
            if abs(offset) > CLOCK_WARN_S and best < MIN_GAIN * at_zero:
                given = self.applied.get("gt_time_offset", 0.0)
                self.warnings.append(
                    f"the ranges fit the ground truth best with its times shifted by "
                    f"{plain(offset)} s (range misfit {best:.3f} m against {at_zero:.3f} m "
                    f"unshifted): a clock offset? set gt_time_offset: {plain(given + offset)} "
                    "in meta.yaml (docs/data_format.md, Clocks and mounting)"
                )
        tilt = gravity_tilt_deg(seq)
        if tilt is not None:
            self.gravity_tilt_deg = tilt
            if tilt > GRAVITY_WARN_DEG:
                self.warnings.append(
                    f"the IMU's mean specific force points {tilt:.0f} deg away from up in the "
                    "ground truth's attitude (at rest it should read +9.8 m/s^2 along up): is "
                    "the IMU mounted rotated in the body? set imu_rotation in meta.yaml "
                    "(docs/data_format.md, Clocks and mounting)"
                )

    @property
    def asynchronous(self) -> bool:
        from nrio.data.steps import ASYNC_FILL

        return self.step_fill < ASYNC_FILL

    def check_anchors(
        self, anchors_w: np.ndarray, planar: bool = False, body_side: str | None = None
    ) -> None:
        """Warn about anchor layouts that leave the pose unobservable (ULS flags such frames)."""
        A = len(anchors_w)
        if A == 0:
            return
        s = np.linalg.svd(anchors_w - anchors_w.mean(0), compute_uv=False)
        scale = max(float(s[0]), 1e-12)
        rank = int((s > 1e-3 * scale).sum()) if s[0] > 1e-9 else 0
        need = 2 if planar else 3
        if A < need + 1 or rank < (need if planar else 2):
            what = {0: "coincident", 1: "colinear", 2: "coplanar"}.get(rank, "")
            self.warnings.append(
                f"{A} anchor(s){', ' + what if what else ''}: the pose is unobservable from "
                "these anchors alone (ULS flags such frames degenerate; the models carry their "
                "prior)"
            )
        elif not planar and body_side is None and anchor_plane(anchors_w)[3]:
            self.warnings.append(
                f"{A} anchors, coplanar: the ranges fit a pose and its mirror image through "
                "their plane; ULS flags such frames mirror_ambiguous unless meta.yaml says "
                "body_side: below|above (or ULS's side option is set)"
            )

    # ------------------------------------------------------------------ output
    def summary(self) -> str:
        parts = [f"{self.steps} steps", f"{self.measurements} ranges"]
        if self.num_dropped:
            why = ", ".join(
                f"{n} {r} (first at line {self.first_line.get(r)})"
                for r, n in sorted(self.dropped.items())
            )
            parts.append(f"dropped {self.num_dropped} of {self.range_rows} rows: {why}")
        if self.imu_samples:
            rate = f" at {self.imu_rate_hz:.4g} Hz" if self.imu_rate_hz else ""
            parts.append(f"{self.imu_samples} IMU samples{rate}")
        else:
            parts.append("no IMU")
        parts.append(
            f"{self.gt_samples} ground-truth poses" if self.gt_samples else "no ground truth"
        )
        if self.steps_outside_gt:
            parts.append(
                f"{self.steps_outside_gt} range step(s) outside the ground truth's span (not "
                "scored, not trained on)"
            )
        return f"{self.source}: " + "; ".join(parts)

    def log(self, logger: logging.Logger = log, resampled: bool = False) -> None:
        """One INFO line, plus one WARNING per dropped reason and per problem (and one for
        asynchronous ranges unless ``resampled``: steps are being assembled from them)."""
        logger.info("loaded %s", self.summary())
        if self.asynchronous and not resampled:
            rate = f"{self.pair_rate_hz:.3g} Hz" if self.pair_rate_hz else "an unknown rate"
            logger.warning(
                "%s: the ranges look asynchronous (each with its own timestamp): the median step "
                "holds %.0f %% of the tag-anchor pairs measured around it, and least squares "
                "and the graph models need synchronous steps; set data.resample_hz (the pairs "
                "are ranged at %s) to assemble them (docs/data_format.md, Asynchronous ranges)",
                self.source,
                100 * self.step_fill,
                rate,
            )
        for r, n in sorted(self.dropped.items()):
            logger.warning(
                "%s: dropped %d range row(s): %s (first at line %s)",
                self.source,
                n,
                r,
                self.first_line.get(r),
            )
        for w in self.warnings:
            logger.warning("%s: %s", self.source, w)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> DataReport:
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        return cls(**known)
