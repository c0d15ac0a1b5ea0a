"""ULS throughput on the indoor mid track: `solve_poses` (the least-squares core over all
frames) vs scipy one frame at a time.

    python bench/uls.py [--threads 1] [--scipy-frames 2000]

Both solve the same planar problems (x, y, yaw at the known height) with the same residual;
`solve_poses` starts every frame from its linear initialisation, scipy at its previous
solution, as a Ceres loop would. Start-up (imports, data loading, one warm-up call that
compiles or loads the compiled core) is excluded. Target: `solve_poses` >= 100x scipy on one
core (the core runs on one thread; ``--threads`` sets torch's).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import lsq_core_mode, machine, update_section  # noqa: E402

from nrio.config import resource  # noqa: E402
from nrio.data.folder import read_sequence  # noqa: E402
from nrio.geometry.poses import quat_to_yaw  # noqa: E402
from nrio.lsq.reference import solve_frame_scipy  # noqa: E402
from nrio.lsq.uls import solve_poses  # noqa: E402


def bench_batched(seq, residual: str, repeats: int) -> tuple[float, np.ndarray]:
    args = [torch.from_numpy(x) for x in (seq.ranges, seq.mask, seq.anchors_w, seq.tags_b)]
    kw = dict(planar=True, height=seq.meta.height, residual=residual)
    solve_poses(*(a[:100] if a.dim() == 3 else a for a in args), **kw)  # warm-up
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = solve_poses(*args, **kw)
        best = min(best, time.perf_counter() - t0)
    return len(seq) / best, res.poses.double().numpy()


def bench_scipy(seq, residual: str, n: int) -> tuple[float, np.ndarray]:
    x = np.array([0.0, 0.0, 0.0])
    out = []
    t0 = time.perf_counter()
    for k in range(n):
        p = solve_frame_scipy(
            seq.ranges[k],
            seq.mask[k],
            seq.anchors_w,
            seq.tags_b,
            x,
            planar=True,
            height=seq.meta.height,
            residual=residual,
        )
        x = np.array([p[0], p[1], quat_to_yaw(p[3:])])
        out.append(p)
    return n / (time.perf_counter() - t0), np.array(out)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--scipy-frames", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    seq = read_sequence(Path(resource("datasets/planar_uwb_cuhksz")) / "mid")
    gt = seq.gt_at_steps()
    rows = []
    for residual in ("squared", "range"):
        sp_fps, sp_poses = bench_scipy(seq, residual, args.scipy_frames)
        fps, poses = bench_batched(seq, residual, args.repeats)
        n = args.scipy_frames
        diff = np.abs(poses[:n, :2] - sp_poses[:, :2]).max()
        rmse = np.sqrt((np.linalg.norm(poses[:, :2] - gt[:, :2], axis=1) ** 2).mean())
        rows.append((residual, fps, sp_fps, fps / sp_fps, diff, rmse))
        print(
            f"{residual:8s} solve_poses {fps:10,.0f} frames/s  "
            f"scipy {sp_fps:7,.0f} frames/s  ratio {fps / sp_fps:6.1f}x  "
            f"max |solve_poses-scipy| {diff:.2e} m  xy RMSE {rmse:.4f} m"
        )
    body = [
        f"`python bench/uls.py --threads {args.threads}` on the indoor mid track "
        f"({len(seq)} frames, 3 tags x 8 anchors, planar); `solve_poses` backend: "
        f"{lsq_core_mode()} (`nrio.lsq.core`). Machine: {machine()}.",
        "",
        "| residual | solve_poses [frames/s] | scipy per frame [frames/s] | ratio "
        "| max abs diff [m] | xy RMSE [m] |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    body += [
        f"| {r} | {f:,.0f} | {s:,.0f} | {x:.1f}x | {e:.1e} | {m:.4f} |" for r, f, s, x, e, m in rows
    ]
    print(f"written to {update_section('ULS throughput', chr(10).join(body))}")


if __name__ == "__main__":
    main()
