"""ESKF: step latency, NEES consistency on Gaussian data, and RMSE next to ULS.

    python bench/eskf.py [--part latency,nees,rmse] [--runs 20] [--duration 60]

latency: one filter step (propagation over the IMU segments of a 10 Hz interval + the updates of
    4 tags x 9 anchors = 36 ranges) on one thread, p50 / p99 over a replayed tunnel flight, for
    both update modes. Target: <= 0.2 ms.
nees: `--runs` Monte-Carlo runs of `--duration` s on `gaussian_scene` (Gaussian-only ranges,
    the simulator's IMU), filter noise = simulator noise, no gate; the run-averaged position and
    attitude NEES against the two-sided 95 % band of chi-square(3 runs) / runs, and the
    fraction of steps inside it.
rmse: ESKF (range noise from the config, and learned on data.train) and ULS on the test
    sequences of the sim_outdoor / sim_tunnel datasets (generated and cached on first use),
    overall and by the labels of labels.csv. Tuning used the val split only.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core: before numpy / torch load BLAS
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from scipy.stats import chi2  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import machine, nearest_anchors, update_section  # noqa: E402

from nrio.baselines.eskf import ESKF, gaussian_scene, pose_nees, prepare  # noqa: E402
from nrio.baselines.uls import ULS  # noqa: E402
from nrio.data.folder import read_split  # noqa: E402
from nrio.evaluation.metrics import frame_errors  # noqa: E402
from nrio.sim.generate import Simulator, ensure_dataset  # noqa: E402
from nrio.sim.labels import read_labels, read_splits  # noqa: E402


def rmse(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


# ------------------------------------------------------------------------------- latency


def bench_latency(update: str, repeats: int = 5) -> dict:
    seq = nearest_anchors(Simulator("tunnel", seed=0).sequence("val", 0).sequence)
    m = ESKF(update=update)
    traj = m.estimate(seq)  # the filter's own run (for the per-step total below)
    t0 = time.perf_counter()
    m.estimate(seq)
    whole = (time.perf_counter() - t0) / len(seq)
    uls = ULS(residual="range")
    t0 = time.perf_counter()
    uls.estimate(seq)
    whole_uls = (time.perf_counter() - t0) / len(seq)
    # Replay: the same filter on the same steps, timing propagate + updates only; `repeats`
    # replays, so that the per-step best of them shows the cost without preemption by other
    # processes (the raw percentiles include it).
    prep = prepare(seq)
    k0 = int(np.argmax(traj.info["status"] == 1))
    uls_traj = m.uls.estimate(seq)
    noise = m.noise
    all_times = []
    for _ in range(repeats):
        kf = m.make_filter(seq)
        m._initialise(kf, seq, prep, uls_traj, k0)
        times, n = [], []
        for k in range(k0 + 1, len(seq)):
            s0, s1 = prep.seg_idx[k - 1], prep.seg_idx[k]
            m0, m1 = prep.meas_idx[k], prep.meas_idx[k + 1]
            f, w, dt = prep.seg_f[s0:s1], prep.seg_w[s0:s1], prep.seg_dt[s0:s1]
            rem = prep.seg_rem[s0:s1]
            z, a, lev = prep.z[m0:m1], prep.anchors[m0:m1], prep.levers[m0:m1]
            t0 = time.perf_counter()
            kf.propagate(f, w, dt, rem)
            kf.update(*kf.range_rows(z, a, lev, noise))
            times.append(time.perf_counter() - t0)
            n.append(m1 - m0)
        all_times.append(times)
        assert min(n) == max(n) == 36, (min(n), max(n))
    all_times = np.array(all_times) * 1e3
    times = all_times.ravel()
    best = all_times.min(axis=0)
    return {
        "update": update,
        "steps": all_times.shape[1],
        "segments": int(np.diff(prep.seg_idx).max()),
        "repeats": repeats,
        "p50": float(np.percentile(times, 50)),
        "p99": float(np.percentile(times, 99)),
        "best_p50": float(np.percentile(best, 50)),
        "best_p99": float(np.percentile(best, 99)),
        "whole": whole * 1e3,
        "whole_uls": whole_uls * 1e3,
    }


# ---------------------------------------------------------------------------------- nees
def bench_nees(runs: int, duration: float, sigma: float = 0.05) -> dict:
    sim = Simulator(gaussian_scene(duration=duration, count=runs, sigma=sigma), seed=0)
    m = ESKF(range_sigma=sigma, range_sigma_per_m=0.0, range_bias=0.0, gate_prob=None, huber=None)
    pos, att, err = [], [], []
    for i in range(runs):
        seq = sim.sequence("test", i).sequence
        traj = m.estimate(seq)
        p, a = pose_nees(traj, seq)
        pos.append(p)
        att.append(a)
        err.append(frame_errors(traj, seq)["xyz"])
    lo, hi = chi2.ppf([0.025, 0.975], 3 * runs) / runs
    out = {"runs": runs, "duration": duration, "lo": lo, "hi": hi, "xyz": rmse(np.concatenate(err))}
    for name, x in (("pos", np.array(pos)), ("att", np.array(att))):
        ok = np.isfinite(x).any(axis=0)  # steps after the filter started in some run
        avg = np.full(x.shape[1], np.nan)
        avg[ok] = np.nanmean(x[:, ok], axis=0)
        out[f"{name}_inside"] = float(np.mean((avg[ok] > lo) & (avg[ok] < hi)))
        out[f"{name}_mean"] = float(np.mean(avg[ok]))
        late = ok & (np.arange(len(avg)) >= len(avg) // 10)
        out[f"{name}_inside_late"] = float(np.mean((avg[late] > lo) & (avg[late] < hi)))
    return out


# ---------------------------------------------------------------------------------- rmse
CONDITIONS = {"outdoor": ["inside_hull"], "tunnel": ["missing_window", "few_anchors"]}


def bench_rmse(scene: str) -> list[tuple]:
    root = ensure_dataset(scene)
    names = read_splits(root)
    train, test = read_split(root, names["train"]), read_split(root, names["test"])
    labels = {s: read_labels(root / s) for s in names["test"]}
    methods = {
        "ULS (squared, the paper's)": ULS(),
        "ULS (range residual)": ULS(residual="range"),
        "ESKF (config noise)": ESKF(),
        "ESKF (learned noise)": ESKF(range_noise="learned").fit(train),
    }
    rows = []
    for name, m in methods.items():
        errs, lab, valid = [], [], []
        t0 = time.perf_counter()
        for seq in test:
            traj = m.estimate(seq)
            errs.append(frame_errors(traj, seq))
            lab.append(labels[seq.name])
            valid.append(traj.valid)
        sec = (time.perf_counter() - t0) / sum(len(s) for s in test)
        xy = np.concatenate([e["xy"] for e in errs])
        xyz = np.concatenate([e["xyz"] for e in errs])
        cond = {}
        for c in CONDITIONS[scene]:
            sel = np.concatenate([lb[c].to_numpy(bool) for lb in lab])
            cond[c] = (rmse(xy[sel]), rmse(xyz[sel]), rmse(xy[~sel]), rmse(xyz[~sel]), sel.mean())
        rows.append((name, rmse(xy), rmse(xyz), float(np.mean(np.concatenate(valid))), sec, cond))
        print(f"{scene} {name:28s} xy {rows[-1][1]:.3f} xyz {rows[-1][2]:.3f} {cond}", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--part", default="latency,nees,rmse")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--duration", type=float, default=60.0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    parts = args.part.split(",")
    if "latency" in parts:
        res = [bench_latency(u) for u in ("batch", "sequential")]
        for r in res:
            print(r)
        body = [
            "`python bench/eskf.py --part latency`: one filter step = propagation over "
            f"{res[0]['segments']} IMU segments (200 Hz IMU, 10 Hz UWB) + 36 range updates "
            f"(4 tags x 9 anchors), replayed {res[0]['repeats']} times over {res[0]['steps']} "
            "steps of a tunnel flight (each tag ranging the 9 nearest anchors), one thread. Raw: "
            "all timings; best of replays: per step the fastest replay (what a step costs when "
            f"no other process preempts it). Machine: {machine()}; load average "
            f"{os.getloadavg()[0]:.1f} when it ran.",
            "",
            "| update | p50 [ms] | p99 [ms] | best of replays p50 [ms] | best of replays p99 "
            "[ms] | whole estimate() per step, ULS included [ms] | of which ULS [ms] |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        body += [
            f"| {r['update']} | {r['p50']:.3f} | {r['p99']:.3f} | {r['best_p50']:.3f} | "
            f"{r['best_p99']:.3f} | {r['whole']:.3f} | {r['whole_uls']:.3f} |"
            for r in res
        ]
        print(f"written to {update_section('ESKF step latency', chr(10).join(body))}")
    if "nees" in parts:
        r = bench_nees(args.runs, args.duration)
        print(r)
        body = [
            f"`python bench/eskf.py --part nees --runs {args.runs} --duration "
            f"{args.duration:g}`: {r['runs']} Monte-Carlo runs of {r['duration']:g} s on "
            "`nrio.baselines.eskf.gaussian_scene` (8 anchors with a height spread, Gaussian-only "
            "ranges sigma 0.05 m, the simulator's IMU noise and bias walks); filter with the same "
            "noise, no gate, no Huber. Run-averaged NEES (3 dof) against the two-sided 95 % band "
            f"[{r['lo']:.2f}, {r['hi']:.2f}]. xyz RMSE {r['xyz']:.3f} m. Machine: {machine()}.",
            "",
            "| NEES | mean (expected 3) | steps inside the band | inside, after the first 10 % |",
            "|---|---:|---:|---:|",
            f"| position | {r['pos_mean']:.2f} | {r['pos_inside']:.1%} | "
            f"{r['pos_inside_late']:.1%} |",
            f"| attitude | {r['att_mean']:.2f} | {r['att_inside']:.1%} | "
            f"{r['att_inside_late']:.1%} |",
        ]
        print(f"written to {update_section('ESKF consistency (NEES)', chr(10).join(body))}")
    if "rmse" in parts:
        body = [
            "`python bench/eskf.py --part rmse`: position RMSE (m) over the test sequences "
            "(seed 0; all frames, the ESKF's first 0.8 s are ULS frames); by condition: "
            "inside / outside the condition's frames. Tuned on val only. "
            f"Machine: {machine()}.",
        ]
        for scene in ("outdoor", "tunnel"):
            rows = bench_rmse(scene)
            conds = CONDITIONS[scene]
            head = " | ".join(f"{c}: xy / xyz | not {c}: xy / xyz" for c in conds)
            body += [
                "",
                f"**sim_{scene}** (test)",
                "",
                f"| method | xy | xyz | valid | ms/step | {head} |",
                "|---|---:|---:|---:|---:|" + "---:|" * (2 * len(conds)),
            ]
            for name, xy, xyz, val, sec, cond in rows:
                cells = " | ".join(
                    f"{cond[c][0]:.3f} / {cond[c][1]:.3f} | {cond[c][2]:.3f} / {cond[c][3]:.3f}"
                    for c in conds
                )
                body.append(
                    f"| {name} | {xy:.3f} | {xyz:.3f} | {val:.3f} | {sec * 1e3:.2f} | {cells} |"
                )
            share = ", ".join(f"{c} {rows[0][5][c][4]:.1%} of the frames" for c in conds)
            body.append(f"\n({share}.)")
        print(f"written to {update_section('ESKF accuracy next to ULS', chr(10).join(body))}")


if __name__ == "__main__":
    main()
