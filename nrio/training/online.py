"""Online use of a trained model: one causal pass over a whole sequence.

The test protocol of the paper: start from the ULS pose, then every step's prior is the model's
own previous estimate; no ground truth is used after the start.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from nrio.data.sequence import Sequence
from nrio.data.trajectory import Trajectory
from nrio.geometry.rotations import pr_to_poses, yaw_rotmat
from nrio.lsq.bias import PairBias
from nrio.models.fusion import STATIC_INPUTS, RangingOdometry
from nrio.training.prepare import IMU_KEYS, first_valid_uls, imu_slots_used, prepare_sequence


def run_online(
    model: RangingOdometry, prep: dict[str, torch.Tensor]
) -> tuple[np.ndarray, np.ndarray]:
    """Estimate every step of one prepared sequence; returns poses [T, 7] and valid [T].

    Batch-1 steps are latency-bound: the pass runs on one thread (extra threads only add
    synchronisation; measured 40x slower scatter_add with 2 threads on a busy 2-core machine).
    """
    return run_online_many(model, [prep])[0]


@torch.no_grad()
def run_online_many(
    model: RangingOdometry,
    preps: list[dict[str, torch.Tensor]],
    threads: int = 1,
    start_yaw_deg: float = 0.0,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """`run_online` over several sequences at once: one batched step per time step.

    Sequences are padded to the longest (their last step repeated without ranges or IMU
    samples, and the results cut back), anchors, tags and IMU samples per step as in training
    (`datamodules.collate_windows`). Each sequence still starts from its own first ULS pose
    and never sees another's data (graphs do not connect items of a batch); the poses equal
    the one-by-one pass to float precision (tested).
    """
    from datamodules.windows import collate_windows

    if not preps:
        return []
    was_training, n_threads = model.training, torch.get_num_threads()
    torch.set_num_threads(threads)
    model.eval()
    lengths = [len(p["ranges"]) for p in preps]
    T = max(lengths)
    keys = [k for k in model.step_inputs]
    items = []
    for i, p in enumerate(preps):
        model.check_inputs(p, "the sequence" if len(preps) == 1 else f"sequence {i}")
        item = {k: _pad_steps(p[k], T, k) for k in keys}
        item.update({k: p[k] for k in STATIC_INPUTS})
        items.append(item)
    batch = collate_windows(items)
    k0 = [first_valid_uls(p) for p in preps]
    p0 = torch.stack([p["uls_pos_w"][k] for p, k in zip(preps, k0, strict=True)])
    R0 = torch.stack([p["uls_R_w"][k] for p, k in zip(preps, k0, strict=True)])
    f_b = None
    if model.uses_imu:
        f_b = torch.stack(
            [
                model.mean_specific_force(p["imu"][k], p["imu_mask"][k])
                for p, k in zip(preps, k0, strict=True)
            ]
        )
    if start_yaw_deg:  # a wrong start heading (robustness studies: bench/recovery.py)
        yaw = torch.full((len(preps),), math.radians(start_yaw_deg), dtype=R0.dtype)
        R0 = yaw_rotmat(yaw) @ R0
    n_rot = torch.stack([p["n_rot"][k] for p, k in zip(preps, k0, strict=True)])
    state = model.initial_state(p0, R0, f_b=f_b, n_rot=n_rot)
    static = {k: batch[k] for k in STATIC_INPUTS}
    B = len(preps)
    ps, Rs = torch.empty(B, T, 3), torch.empty(B, T, 3, 3)
    for k in range(T):
        x = dict(static)
        for key in keys:
            x[key] = batch[key][:, k]
        if "imu_mask" in x:  # this step's samples only (the rest is masked padding)
            s = imu_slots_used(x["imu_mask"])
            x.update({key: x[key][:, :s] for key in IMU_KEYS})
        state, _ = model.step(state, x)
        ps[:, k], Rs[:, k] = state["p"], state["R"]
    model.train(was_training)
    torch.set_num_threads(n_threads)
    out = []
    for i, (p, n) in enumerate(zip(preps, lengths, strict=True)):
        poses = pr_to_poses(ps[i, :n].double(), Rs[i, :n].double()).numpy()
        if not np.isfinite(poses).all():
            raise FloatingPointError(f"{model.name}: non-finite pose in an online pass ({i})")
        out.append((poses, p["mask"].flatten(1).any(-1).numpy()))
    return out


def checked_rotation_correction(model: RangingOdometry, value: str | None, key: str) -> str | None:
    """``value`` (None: keep the trained one) if ``model`` can take it as the rotation
    correction of its online passes (`RangingOdometry.rotation_correction`), else a
    `ConfigError` naming ``key`` (``ranging`` for a variant without an IMU). It only checks,
    so that a bad value fails before any work; the caller sets it when the passes come."""
    from nrio.config_schema import ConfigError

    if value is None:
        return None
    try:
        model.check_rotation_correction(str(value))
    except ValueError as e:
        raise ConfigError(key, str(e)) from None
    return str(value)


def _pad_steps(v: torch.Tensor, T: int, key: str) -> torch.Tensor:
    """Pad a per-step tensor to T steps by repeating its last step, without measurements."""
    n = len(v)
    if n == T:
        return v
    tail = v[-1:].expand(T - n, *v.shape[1:]).clone()
    if key in ("mask", "imu_mask"):
        tail = torch.zeros_like(tail)
    return torch.cat([v, tail])


class ModelMethod:
    """A trained model as a method of the evaluation runner (``estimate(Sequence)``)."""

    needs_training = False

    def __init__(
        self,
        model: RangingOdometry,
        uls: dict | None = None,
        name: str | None = None,
        start_yaw_deg: float = 0.0,
        range_bias: PairBias | None = None,
    ):
        """``start_yaw_deg``: turn every start pose by this yaw (default 0: the ULS pose);
        ``range_bias``: the pair biases the model was trained to read its ranges without."""
        self.model, self.uls, self.name = model, dict(uls or {}), name or model.name
        self.start_yaw_deg = float(start_yaw_deg)
        self.range_bias = range_bias

    @classmethod
    def from_checkpoint_info(cls, model: RangingOdometry, info: dict, **kw) -> ModelMethod:
        """A loaded checkpoint (`load_model`) with the inputs it was trained on: its ULS prior
        options and, if it has one, its range-bias table."""
        return cls(
            model,
            info.get("prior_uls") or {},
            range_bias=PairBias.from_records(info.get("range_bias")),
            **kw,
        )

    def fit(self, train):
        return self

    def estimate(self, seq: Sequence) -> Trajectory:
        return self.estimate_many([seq])[0]

    def estimate_many(self, seqs: list[Sequence]) -> list[Trajectory]:
        """All sequences in one batched online pass (`run_online_many`)."""
        preps = [prepare_sequence(s, self.uls, range_bias=self.range_bias) for s in seqs]
        # The rotation is an estimate where an IMU integrates it or the tags fix it.
        return [
            Trajectory(
                s.t,
                poses,
                valid,
                rot_valid=np.full(len(s.t), self.model.uses_imu or bool(p["rot_observed"])),
            )
            for s, p, (poses, valid) in zip(
                seqs,
                preps,
                run_online_many(self.model, preps, start_yaw_deg=self.start_yaw_deg),
                strict=True,
            )
        ]
