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
from nrio.models.fusion import STATIC_INPUTS, RangingOdometry, State
from nrio.training.prepare import IMU_KEYS, imu_slots_used, prepare_sequence


def run_online(
    model: RangingOdometry, prep: dict[str, torch.Tensor]
) -> tuple[np.ndarray, np.ndarray]:
    """Estimate every step of one prepared sequence; returns poses [T, 7] and valid [T].

    Batch-1 steps are latency-bound: the pass runs on one thread (extra threads only add
    synchronisation).
    """
    return run_online_many(model, [prep])[0]


def online_step(
    model: RangingOdometry,
    state: dict[str, torch.Tensor] | None,
    started: torch.Tensor,
    x: dict[str, torch.Tensor],
    can_start: torch.Tensor,
    start_yaw_deg: float = 0.0,
):
    """One step of B online runs: what the offline pass (`run_online_many`) and the
    `Localizer` both run per step.

    A run that has not started starts at this step where ``can_start`` [B] (its ULS pose is
    valid and the step has a previous one, so that its duration and IMU samples are those of an
    interval), from that pose (levelled with the step's mean specific force, IMU variants;
    turned by ``start_yaw_deg``: robustness studies, bench/recovery.py); then every started run
    takes one `RangingOdometry.step`. Returns the new state, which runs have started [B], and
    the poses (p [B,3], R [B,3,3]): the estimate of a started run, the step's ULS pose of
    another (not an estimate).
    """
    if state is not None and bool(started.all()):  # every run is running (a Localizer's steps)
        state, _ = model.step(state, x)
        return state, started, (state["p"], state["R"])
    begin = ~started & can_start
    now = started | begin
    if bool(begin.any()) or state is None:
        R0 = x["uls_R_w"]
        if start_yaw_deg:
            yaw = torch.full(R0.shape[:1], math.radians(start_yaw_deg), dtype=R0.dtype)
            R0 = yaw_rotmat(yaw) @ R0
        imu = {k: x[k] for k in ("imu", "imu_mask") if k in x}
        fresh = model.initial_state(x["uls_pos_w"], R0, n_rot=x["n_rot"], **imu)
        state = fresh if state is None else _select(started, state, fresh)
    if not bool(now.any()):
        return state, now, (x["uls_pos_w"], x["uls_R_w"])
    state, _ = model.step(state, x)
    keep = now[:, None]
    p = torch.where(keep, state["p"], x["uls_pos_w"].to(state["p"].dtype))
    R = torch.where(keep[..., None], state["R"], x["uls_R_w"].to(state["R"].dtype))
    return state, now, (p, R)


@torch.no_grad()
def run_online_many(
    model: RangingOdometry,
    preps: list[dict[str, torch.Tensor]],
    threads: int = 1,
    start_yaw_deg: float = 0.0,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """`run_online` over several sequences at once: one batched `online_step` per time step.

    Sequences are padded to the longest (their last step repeated without ranges or IMU
    samples, and the results cut back), anchors, tags and IMU samples per step as in training
    (`datamodules.collate_windows`). Each run starts at its first step after a valid ULS pose
    (`online_step`) and never sees another's data (graphs do not connect items of a batch); the
    poses equal the one-by-one pass to float precision (tested). A step is valid where its run
    has started and it has ranges.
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
    static = {k: batch[k] for k in STATIC_INPUTS}
    B = len(preps)
    ps, Rs = torch.empty(B, T, 3), torch.empty(B, T, 3, 3)
    started = torch.zeros(B, T, dtype=torch.bool)
    state, now = None, torch.zeros(B, dtype=torch.bool)
    for k in range(T):
        x = dict(static)
        for key in keys:
            x[key] = batch[key][:, k]
        if "imu_mask" in x:  # this step's samples only (the rest is masked padding)
            s = imu_slots_used(x["imu_mask"])
            x.update({key: x[key][:, :s] for key in IMU_KEYS})
        can_start = x["uls_valid"] & (k > 0)
        state, now, (ps[:, k], Rs[:, k]) = online_step(
            model, state, now, x, can_start, start_yaw_deg
        )
        started[:, k] = now
    model.train(was_training)
    torch.set_num_threads(n_threads)
    out = []
    for i, (p, n) in enumerate(zip(preps, lengths, strict=True)):
        poses = pr_to_poses(ps[i, :n].double(), Rs[i, :n].double()).numpy()
        if not np.isfinite(poses).all():
            raise FloatingPointError(f"{model.name}: non-finite pose in an online pass ({i})")
        out.append((poses, (started[i, :n] & p["mask"].flatten(1).any(-1)).numpy()))
    return out


def _select(keep: torch.Tensor, a: State, b: State) -> State:
    """Per item of the batch: state ``a`` where ``keep`` [B], else ``b`` (same keys)."""
    out = {}
    for key, va in a.items():
        m = keep[None, :, None] if key == "h" else keep.view(-1, *([1] * (va.dim() - 1)))
        out[key] = torch.where(m, va, b[key])  # the GRU state is [layers, B, H]
    return out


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
