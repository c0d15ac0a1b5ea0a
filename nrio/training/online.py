"""Online use of a trained model: one causal pass over a whole sequence.

The test protocol of the paper: start from the ULS pose, then every step's prior is the model's
own previous estimate; no ground truth is used after the start.
"""

from __future__ import annotations

import numpy as np
import torch

from nrio.data.sequence import Sequence
from nrio.data.trajectory import Trajectory
from nrio.geometry.rotations import pr_to_poses
from nrio.models.fusion import STATIC_INPUTS, RangingOdometry
from nrio.training.prepare import first_valid_uls, prepare_sequence


@torch.no_grad()
def run_online(
    model: RangingOdometry, prep: dict[str, torch.Tensor]
) -> tuple[np.ndarray, np.ndarray]:
    """Estimate every step of one prepared sequence; returns poses [T, 7] and valid [T]."""
    was_training, threads = model.training, torch.get_num_threads()
    # Batch-1 steps are latency-bound: extra threads only add synchronisation (measured 40x
    # slower scatter_add with 2 threads on a busy 2-core machine).
    torch.set_num_threads(1)
    model.eval()
    model.check_inputs(prep, "the sequence")
    k0 = first_valid_uls(prep)
    # The start: the first ULS pose (IR variants: levelled with the accelerometer, at rest).
    f_b = None
    if model.uses_imu:
        f_b = model.mean_specific_force(prep["imu"][k0][None], prep["imu_mask"][k0][None])
    state = model.initial_state(prep["uls_pos_w"][k0][None], prep["uls_R_w"][k0][None], f_b=f_b)
    static = {k: prep[k][None] for k in STATIC_INPUTS}
    T = len(prep["ranges"])
    ps, Rs = torch.empty(T, 3), torch.empty(T, 3, 3)
    for k in range(T):
        x = dict(static)
        for key in model.step_inputs:
            x[key] = prep[key][k][None]
        state, _ = model.step(state, x)
        ps[k], Rs[k] = state["p"][0], state["R"][0]
    model.train(was_training)
    torch.set_num_threads(threads)
    poses = pr_to_poses(ps.double(), Rs.double()).numpy()
    valid = prep["mask"].flatten(1).any(-1).numpy()
    if not np.isfinite(poses).all():
        raise FloatingPointError(f"{model.name}: non-finite pose in an online pass")
    return poses, valid


class ModelMethod:
    """A trained model as a method of the evaluation runner (``estimate(Sequence)``)."""

    needs_training = False

    def __init__(self, model: RangingOdometry, uls: dict | None = None, name: str | None = None):
        self.model, self.uls, self.name = model, dict(uls or {}), name or model.name

    def fit(self, train):
        return self

    def estimate(self, seq: Sequence) -> Trajectory:
        poses, valid = run_online(self.model, prepare_sequence(seq, self.uls))
        return Trajectory(seq.t, poses, valid)
