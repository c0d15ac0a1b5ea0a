"""`collate_windows`: windows stacked into a batch, padded to the batch's largest tag, anchor
and IMU-step counts, the padding masked."""

from __future__ import annotations

import torch

from datamodules.windows import collate_windows


def _window(K=4, M=2, A=3, S=12, samples=5, long_step=None):
    g = torch.Generator().manual_seed(S + samples)
    n = torch.full((K,), samples)
    if long_step is not None:
        n[long_step] = S
    imu_mask = torch.arange(S)[None] < n[:, None]  # each step's samples fill its first slots
    return {
        "ranges": torch.rand(K, M, A, generator=g),
        "mask": torch.ones(K, M, A, dtype=torch.bool),
        "anchors_w": torch.randn(A, 3, generator=g),
        "tags_b": torch.randn(M, 3, generator=g),
        "tag_valid": torch.ones(M, dtype=torch.bool),
        "imu": torch.randn(K, S, 6, generator=g) * imu_mask[..., None],
        "imu_dt": torch.full((K, S), 0.005) * imu_mask,
        "imu_mask": imu_mask,
    }


def test_imu_steps_are_cut_to_the_most_samples_a_step_of_the_batch_holds():
    # windows of sequences padded to 180 slots (one long gap elsewhere in the flight)
    a, b = _window(S=180, samples=20), _window(S=40, samples=12)
    batch = collate_windows([a, b])
    assert batch["imu"].shape == (2, 4, 20, 6) and batch["imu_mask"].shape == (2, 4, 20)
    torch.testing.assert_close(batch["imu"][0], a["imu"][:, :20], rtol=0, atol=0)
    torch.testing.assert_close(batch["imu"][1, :, :12], b["imu"][:, :12], rtol=0, atol=0)
    assert not batch["imu_mask"][1, :, 12:].any() and not batch["imu"][1, :, 12:].any()
    assert batch["imu_mask"].sum() == a["imu_mask"].sum() + b["imu_mask"].sum()  # none lost
    # the window that holds the long step keeps all its samples
    c = _window(S=180, samples=20, long_step=2)
    assert collate_windows([a, c])["imu"].shape[2] == 180


def test_tags_and_anchors_are_padded_and_masked():
    batch = collate_windows([_window(M=2, A=3), _window(M=3, A=5)])
    assert batch["ranges"].shape == (2, 4, 3, 5) and batch["anchors_w"].shape == (2, 5, 3)
    assert not batch["mask"][0, :, 2:].any() and not batch["mask"][0, :, :, 3:].any()
    assert batch["tag_valid"].tolist() == [[True, True, False], [True, True, True]]
