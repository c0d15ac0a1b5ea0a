"""ULS-kNN: ULS after subtracting a pose-dependent per-pair range bias looked up by kNN.

ULS-calib removes a constant bias per tag-anchor pair; what remains is systematic too (it
depends on where the body is and which way it faces: antenna patterns, the body's own
shadowing, multipath). ULS-kNN learns it: on the training tracks every step gives a feature
vector from the ground-truth pose,

    planar:  (x, y, s cos psi, s sin psi)
    6-DoF:   (x, y, z, s cos psi, s sin psi)

(psi: heading, s: ``heading_scale`` in metres, so that a heading change of dpsi radians counts
as about s * dpsi metres), and a target per tag-anchor pair: the measured minus the true range
(NaN where the pair was not measured). A `scipy.spatial.cKDTree` indexes the features.

Estimation is online and causal. Step k looks the bias up at the estimate of step k-1,
averaging each pair over the neighbours that measured it (NaN-aware; a pair that none of them
measured falls back to its constant ULS-calib bias, a pair never seen in training to 0 with a
warning), subtracts it from step k's ranges, and solves step k alone, starting from the
previous estimate. Steps k+1, ... are never read. The first step (and any step after a gap of
more than ``reinit_after`` seconds without a valid estimate) starts from the plain ULS-calib
solution of that step, which is then refined with the bias looked up at it.

The per-step solve is `nrio.lsq.uls.FrameSolver`, the one-frame counterpart of
`nrio.lsq.uls.solve_poses` (about 0.5 ms per step, look-up included, on the indoor data).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch
from scipy.spatial import cKDTree

from nrio.baselines.uls import ULSCalib
from nrio.data.sequence import Sequence
from nrio.data.trajectory import Trajectory
from nrio.geometry.poses import quat_to_yaw
from nrio.lsq.bias import range_errors
from nrio.lsq.uls import STATUS_OK, STATUS_TOO_FEW, FrameSolver, solve_poses

WEIGHTS = ("uniform", "distance")


# --------------------------------------------------------------------------- features
def pose_features(poses: np.ndarray, heading_scale: float, use_z: bool) -> np.ndarray:
    """kNN features [T, 4] (x, y, s cos psi, s sin psi) or [T, 5] with z, from poses [T, 7]."""
    poses = np.atleast_2d(poses)
    psi = quat_to_yaw(poses[:, 3:7])
    cols = [poses[:, 0], poses[:, 1]]
    if use_z:
        cols.append(poses[:, 2])
    cols += [heading_scale * np.cos(psi), heading_scale * np.sin(psi)]
    return np.stack(cols, axis=-1)


class PoseBiasMap:
    """Per tag-anchor pair range error as a kNN function of the body pose.

    Args:
        k: neighbours per query.
        heading_scale: metres per unit of (cos psi, sin psi) in the feature distance.
        weights: ``uniform`` (plain mean) or ``distance`` (inverse-distance weighted mean).
        max_distance: neighbours farther than this (feature metres) are ignored; ``None``: any.
    """

    def __init__(
        self,
        k: int = 300,
        heading_scale: float = 0.1,
        weights: str = "uniform",
        max_distance: float | None = None,
    ):
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        if heading_scale < 0:
            raise ValueError(f"heading_scale must be >= 0, got {heading_scale}")
        if weights not in WEIGHTS:
            raise ValueError(f"unknown weights {weights!r}; choose one of {WEIGHTS}")
        self.k, self.heading_scale, self.weights = int(k), float(heading_scale), weights
        self.max_distance = math.inf if max_distance is None else float(max_distance)
        self.tree: cKDTree | None = None

    def fit(self, sequences: list[Sequence]) -> PoseBiasMap:
        for seq in sequences:
            if not seq.has_gt:
                raise ValueError(
                    f"sequence {seq.name!r} has no ground truth to fit the bias map on"
                )
        self.use_z = not all(seq.meta.planar for seq in sequences)
        pairs: dict[tuple[str, str], int] = {}
        for seq in sequences:
            for tag in seq.tag_ids:
                for anchor in seq.anchor_ids:
                    pairs.setdefault((tag, anchor), len(pairs))
        feats, targets = [], []
        anchors: dict[str, np.ndarray] = {}
        for seq in sequences:
            err = range_errors(seq).reshape(seq.num_steps, -1)  # [T, M*A]
            cols = [pairs[(t, a)] for t in seq.tag_ids for a in seq.anchor_ids]
            y = np.full((seq.num_steps, len(pairs)), np.nan)
            y[:, cols] = err
            keep = np.isfinite(err).any(-1)
            feats.append(pose_features(seq.gt_at_steps()[keep], self.heading_scale, self.use_z))
            targets.append(y[keep])
            for a, pos in zip(seq.anchor_ids, seq.anchors_w, strict=True):
                anchors.setdefault(a, pos)
        x = np.concatenate(feats)
        if len(x) == 0:
            raise ValueError("no valid ranges in the training sequences to fit the bias map on")
        self.pairs = pairs
        self.targets = np.concatenate(targets)  # [N, P] NaN where not measured
        self.anchors = anchors
        self.tree = cKDTree(x)
        return self

    def columns(self, seq: Sequence) -> np.ndarray:
        """Column of each (tag, anchor) pair of ``seq`` [M*A] (-1: never seen in fit)."""
        return np.array(
            [self.pairs.get((t, a), -1) for t in seq.tag_ids for a in seq.anchor_ids], dtype=int
        )

    def check_frame(self, seq: Sequence, tol: float = 0.05) -> None:
        """Warn if anchors shared with the training data moved (the map is tied to W)."""
        moved = [
            a
            for a, pos in zip(seq.anchor_ids, seq.anchors_w, strict=True)
            if a in self.anchors and np.linalg.norm(pos - self.anchors[a]) > tol
        ]
        if moved:
            warnings.warn(
                f"sequence {seq.name!r}: anchor(s) {moved} lie more than {tol} m from their "
                "training positions; the pose-indexed bias map may not apply",
                stacklevel=3,
            )

    def for_sequence(self, seq: Sequence) -> tuple[np.ndarray, np.ndarray]:
        """The targets in the pair order of ``seq`` ([N, M*A]), as `query` takes them."""
        cols = self.columns(seq)
        targets = np.full((self.tree.n, len(cols)), np.nan)
        seen = cols >= 0
        targets[:, seen] = self.targets[:, cols[seen]]
        return self.prepare(targets)

    @staticmethod
    def prepare(targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Targets [N, P] with NaN -> (values with 0 for NaN, 1.0 where finite)."""
        finite = np.isfinite(targets)
        return np.where(finite, targets, 0.0), finite.astype(np.float64)

    def query(
        self, pose: np.ndarray, prepared: tuple[np.ndarray, np.ndarray], fallback: np.ndarray
    ) -> np.ndarray:
        """Bias [P] at one pose [7]: per pair, the (weighted) mean over the neighbours that
        measured it; ``fallback`` [P] for pairs that none of them measured.

        ``prepared``: `prepare` (or `for_sequence`) output.
        """
        f = pose_features(pose, self.heading_scale, self.use_z)[0]
        k = min(self.k, self.tree.n)
        dist, idx = self.tree.query(f, k=k, distance_upper_bound=self.max_distance)
        dist, idx = np.atleast_1d(dist), np.atleast_1d(idx)
        ok = idx < self.tree.n  # cKDTree marks missing neighbours (beyond the bound) with n
        if not ok.all():
            dist, idx = dist[ok], idx[ok]
        if len(idx) == 0:
            return fallback
        if self.weights == "uniform":
            w = np.ones(len(idx))
        else:
            w = 1.0 / np.maximum(dist, 1e-9)
        values, finite = prepared
        den = w @ finite[idx]
        num = w @ values[idx]
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), fallback)


# ------------------------------------------------------------------------------ method
class ULSKnn(ULSCalib):
    """ULS on ranges minus a per-pair bias looked up by kNN at the previous estimate.

    The defaults of ``k`` and ``heading_scale`` are the values chosen on the indoor validation
    split (conf/method/uls_knn.yaml, which also sets ``residual=range``, ``bias_estimator=mean``).

    Args (beyond `ULSCalib`'s):
        k, heading_scale, weights, max_distance: the bias map (`PoseBiasMap`).
        reinit_after: after this many seconds without a valid estimate, restart from the
            plain ULS-calib solution of the current step instead of the stale estimate.
        max_iters, tol, step_tol: the per-step Levenberg-Marquardt (as `solve_poses`).
    """

    def __init__(
        self,
        name: str = "uls_knn",
        k: int = 300,
        heading_scale: float = 0.1,
        weights: str = "uniform",
        max_distance: float | None = None,
        reinit_after: float = 1.0,
        max_iters: int = 30,
        tol: float = 1e-8,
        step_tol: float = 1e-5,
        **kw,
    ):
        super().__init__(name=name, **kw)
        self.map = PoseBiasMap(k, heading_scale, weights, max_distance)
        self.reinit_after = float(reinit_after)
        self.lm_kw = dict(max_iters=int(max_iters), tol=float(tol), step_tol=float(step_tol))

    def fit(self, train: list[Sequence]) -> ULSKnn:
        if not train:
            raise ValueError(f"{self.name}: no training sequences")
        missing = [s.name for s in train if not s.has_gt]
        if missing:
            raise ValueError(
                f"{self.name}: training sequence(s) {missing} have no ground truth to fit on"
            )
        super().fit(train)  # the constant per-pair bias: start-up solve and fallback
        self.map.fit(train)
        return self

    def _bootstrap(self, seq: Sequence, mask: np.ndarray, k: int, const: np.ndarray):
        """The plain ULS-calib solution of step k alone (pose [7], status)."""
        d = np.where(mask[k], seq.ranges[k] - const, 0.0)
        res = solve_poses(
            torch.from_numpy(d[None]),
            torch.from_numpy(mask[k][None]),
            torch.from_numpy(seq.anchors_w),
            torch.from_numpy(seq.tags_b),
            planar=seq.meta.planar,
            height=seq.meta.height,
            **self.solver_kw,
        )
        return res.poses[0].double().numpy(), int(res.status[0])

    def estimate(self, seq: Sequence) -> Trajectory:
        if not self.fitted:
            raise RuntimeError(f"{self.name}: call fit() on the training sequences first")
        self.map.check_frame(seq)
        M, A = seq.num_tags, seq.num_anchors
        const = self.bias.table(seq)  # [M, A]; warns about pairs never seen in training
        prepared = self.map.for_sequence(seq)
        fallback = const.reshape(-1)
        solver = FrameSolver(
            seq.anchors_w,
            seq.tags_b,
            planar=seq.meta.planar,
            height=seq.meta.height,
            residual=self.solver_kw["residual"],
            robust=self.solver_kw["robust"],
            robust_scale=self.solver_kw["robust_scale"],
            max_dop=self.solver_kw["max_dop"],
            max_residual=self.solver_kw["max_residual"],
            **self.lm_kw,
        )
        mask = seq.mask & np.isfinite(seq.ranges) & (seq.ranges > 0)
        T = seq.num_steps
        poses = np.zeros((T, 7))
        valid = np.zeros(T, dtype=bool)
        status = np.zeros(T, dtype=np.int8)
        num_ranges = mask.reshape(T, -1).sum(-1)
        dop = np.full(T, np.inf)
        prev, prev_t = None, -math.inf  # the last valid estimate and its time
        for k in range(T):
            if num_ranges[k] < solver.setup.dof:
                status[k] = STATUS_TOO_FEW
                poses[k] = prev if prev is not None else self._bootstrap(seq, mask, k, const)[0]
                continue
            if prev is None or seq.t[k] - prev_t > self.reinit_after:
                start, status[k] = self._bootstrap(seq, mask, k, const)
                if status[k] != STATUS_OK:  # no estimate to look the bias up at
                    poses[k] = prev if prev is not None else start
                    continue
            else:
                start = prev
            bias = self.map.query(start, prepared, fallback).reshape(M, A)
            d = np.where(mask[k], seq.ranges[k] - bias, 0.0)
            pose, status[k], _, dop[k] = solver.solve(d, mask[k], start)
            if status[k] == STATUS_OK:
                poses[k], valid[k], prev, prev_t = pose, True, pose, seq.t[k]
            else:
                poses[k] = prev if prev is not None else pose
        info = {"status": status, "num_ranges": num_ranges, "dop": dop}
        return Trajectory(seq.t, poses, valid, info, rot_valid=np.full(T, solver.rotation))
