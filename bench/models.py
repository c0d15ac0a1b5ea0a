"""The learned models: online step latency, training throughput, scaling, peak training memory.

    python bench/models.py [--part latency,throughput,scaling,memory] [--quick] [--repeats 3]

latency: `nrio.localizer.Localizer.step` (batch 1, one thread, after 100 warm-up steps) of UG,
    ULSG and IR-ULSG, untrained (weights do not change the cost), over >= 1,000 streamed steps,
    replayed ``--repeats`` times: raw p50 / p99 of every step, and p50 / p99 of the per-step
    best of the replays (the cost without preemption by other processes). Two geometries:
    8 anchors x 3 tags (the simulated indoor scene, its test flight, with IMU) and 9 anchors x
    4 tags (the simulated tunnel, every tag ranging the 9 anchors nearest to the body). A
    "before" row per variant runs the reference code path (the PyG modules).
    Targets: p50 <= 2 ms (UG, ULSG), <= 3 ms (IR-ULSG).
throughput: training steps (`NRIOModule.augmented`: the augmentations; + forward + loss +
    backward + AdamW step) on the default
    windows of ULSG / experiment=indoor (real indoor data) and IR-ULSG / experiment=tunnel
    (sim_tunnel, generated and cached on first use), two threads; time steps per second
    counted as windows x window length, and the time of one epoch of the training windows.
    Target: an indoor epoch (~44,000 time steps) <= 60 s.
scaling: Localizer step latency (ULSG, one thread) and training cost (ULSG, batch 32 x 16
    steps) on synthetic scenes with A = 4 ... 64 anchors and
    M = 1 ... 8 tags.
memory: peak resident memory (ru_maxrss) of the default `nrio-train` (experiment=indoor
    model=ulsg, evaluation and baselines included), shortened to --memory-batches training
    batches of one epoch. Target: <= 4 GB.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "2")
os.environ.setdefault("MKL_NUM_THREADS", "2")

import argparse  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import roma  # noqa: E402
import torch  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402
from hydra.utils import instantiate  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import lsq_core_mode, machine, nearest_anchors, update_section  # noqa: E402

from nrio.config import config_dir  # noqa: E402
from nrio.geometry.poses import tag_positions_w  # noqa: E402
from nrio.localizer import Localizer  # noqa: E402
from nrio.sim.generate import Simulator  # noqa: E402
from nrio.training.prepare import step_durations  # noqa: E402

VARIANTS = ("ug", "ulsg", "ir_ulsg")
TARGET_MS = {"ug": 2.0, "ulsg": 2.0, "ir_ulsg": 3.0}
REPO = Path(__file__).resolve().parent.parent


def load() -> str:
    return "/".join(f"{x:.1f}" for x in os.getloadavg())


def compose_train(overrides: list[str]):
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        return compose("train", overrides=overrides)


def make_model(experiment: str, variant: str, seed: int = 0):
    cfg = compose_train([f"experiment={experiment}", f"model={variant}"])
    torch.manual_seed(seed)
    return instantiate(cfg.model), dict(cfg.prior_uls)


def pct(x, q) -> float:
    return float(np.percentile(x, q))


# ------------------------------------------------------------------------------- latency


def stream_inputs(seq):
    """Per step: (t, ranges with NaN for missing, imu_t, imu) as a robot would deliver them."""
    dt = step_durations(seq.t)
    out = []
    for k, t in enumerate(seq.t):
        lo = seq.t[k - 1] if k else t - dt[0]
        if seq.imu_t is not None:
            sel = (seq.imu_t > lo) & (seq.imu_t <= t)
            imu_t, imu = seq.imu_t[sel], seq.imu[sel]
        else:
            imu_t = imu = None
        out.append((float(t), np.where(seq.mask[k], seq.ranges[k], np.nan), imu_t, imu))
    return out, float(dt[0])


def time_localizer(
    model, seq, uls: dict, repeats: int, warmup: int = 100, max_steps=None, from_gt=False, **kw
) -> dict:
    steps, _ = stream_inputs(seq)
    if max_steps:
        steps = steps[: warmup + max_steps]
    all_times, all_uls = [], []
    for _ in range(repeats):
        loc = Localizer(
            model,
            seq.anchors_w,
            seq.tags_b,
            planar=seq.meta.planar,
            height=seq.meta.height,
            body_side=seq.meta.body_side,
            uls=uls,
            **kw,
        )
        if from_gt:  # start running at once (ULS may never solve, e.g. one tag: no heading)
            gt = torch.from_numpy(seq.gt_at_steps()[:1]).to(loc.dtype)
            loc.state = model.initial_state(gt[:, :3], roma.unitquat_to_rotmat(gt[:, 3:]))
        times, uls_times = [], []
        solve = loc._uls.solve_uls  # time the one-frame ULS inside the step (0 where not solved)

        def timed_solve(*a, _solve=solve, _acc=uls_times, **k):
            t0 = time.perf_counter()
            out = _solve(*a, **k)
            _acc[-1] += time.perf_counter() - t0
            return out

        loc._uls.solve_uls = timed_solve
        for t, r, imu_t, imu in steps:
            uls_times.append(0.0)
            t0 = time.perf_counter()
            loc.step(t, r, imu_t=imu_t, imu=imu)
            times.append(time.perf_counter() - t0)
        all_times.append(times[warmup:])
        all_uls.append(uls_times[warmup:])
    a = np.array(all_times) * 1e3
    best_i = a.argmin(axis=0)
    best = a.min(axis=0)
    uls_best = (np.array(all_uls) * 1e3)[best_i, np.arange(a.shape[1])]
    return {
        "uls_best_p50": pct(uls_best, 50),
        "steps": a.shape[1],
        "p50": pct(a, 50),
        "p99": pct(a, 99),
        "best_p50": pct(best, 50),
        "best_p99": pct(best, 99),
        "ranges": float(seq.mask[warmup : warmup + a.shape[1]].sum((1, 2)).mean()),
        "load": load(),
    }


def bench_latency(repeats: int, quick: bool) -> list[dict]:
    torch.set_num_threads(1)
    scenes = [
        ("8 x 3", "indoor", Simulator("indoor", seed=0).sequence("test", 0).sequence),
        (
            "9 x 4",
            "tunnel",
            nearest_anchors(Simulator("tunnel", seed=0).sequence("test", 0).sequence),
        ),
    ]
    rows = []
    for geo, experiment, seq in scenes:
        for variant in VARIANTS:
            model, uls = make_model(experiment, variant)
            r = time_localizer(model, seq, uls, repeats, max_steps=300 if quick else None)
            rows.append({"geometry": geo, "variant": variant, "path": "fast", **r})
            print(rows[-1], flush=True)
            model.measurement.net.fast = False  # the reference path: the PyG modules
            r = time_localizer(model, seq, uls, 1, max_steps=100 if quick else 300)
            rows.append({"geometry": geo, "variant": variant, "path": "before", **r})
            print(rows[-1], flush=True)
    return rows


def write_latency(rows: list[dict], repeats: int) -> None:
    lines = [
        "| anchors x tags | variant | code path | steps | ranges/step | p50 [ms] | p99 [ms] "
        "| best-of p50 [ms] | best-of p99 [ms] | of which ULS, p50 [ms] | target p50 | met "
        "| load avg 1/5/15 min |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---|",
    ]
    for r in rows:
        tgt = TARGET_MS[r["variant"]]
        met = ("yes" if r["best_p50"] <= tgt else "no") if r["path"] == "fast" else ""
        uls = f"{r['uls_best_p50']:.3f}" if r["path"] == "fast" else "–"
        lines.append(
            f"| {r['geometry']} | {r['variant']} | {r['path']} | {r['steps']} | {r['ranges']:.1f} "
            f"| {r['p50']:.3f} | {r['p99']:.3f} | {r['best_p50']:.3f} | {r['best_p99']:.3f} "
            f"| {uls} | {tgt:.0f} ms | {met} | {r['load']} |"
        )
    update_section(
        "Online step latency (Localizer)",
        f"`python bench/models.py --part latency --repeats {repeats}`: `Localizer.step` "
        "(nominal frame, one-frame ULS, IMU inputs, one `RangingOdometry.step`, the pose out), "
        "batch 1, one torch thread, untrained weights, after 100 warm-up steps. 8 x 3: the "
        "simulated indoor test flight (20 Hz, IMU); 9 x 4: the simulated tunnel test flight, "
        "each tag ranging the 9 anchors nearest to the body (coplanar anchors: ULS solves each "
        "step twice, for the pose and its mirror image). fast: this code; before: the PyG "
        "modules (one replay of fewer steps). Raw: all "
        f"timings of {repeats} replays; best-of: per step the fastest replay (the cost without "
        "preemption by the other processes of this shared machine; 'met' judges it); of which "
        "ULS: the one-frame ULS solve inside those best-of steps (UG does not solve it once "
        "running). One-frame ULS backend: "
        f"{lsq_core_mode()} (`nrio.lsq.core`). "
        f"Machine: {machine()}.\n\n" + "\n".join(lines),
    )


# ---------------------------------------------------------------------------- throughput
def train_setup(overrides: list[str]):
    from nrio.cli.train import build

    run_dir = tempfile.mkdtemp(prefix="nrio_bench_")
    cfg = compose_train([*overrides, "logger=none", f"paths.run_dir={run_dir}"])
    torch.manual_seed(cfg.seed)
    dm, module, _ = build(cfg)
    dm.setup("fit")
    opt = module.configure_optimizers()
    opt = opt["optimizer"] if isinstance(opt, dict) else opt
    return cfg, dm, module, opt


def train_batch(module, opt, batch) -> float:
    t0 = time.perf_counter()
    batch = module.augmented(batch)  # with the ULS prior solved again where ranges were dropped
    _, losses = module._forward_loss(batch, train=True)
    opt.zero_grad(set_to_none=True)
    losses["loss"].backward()
    torch.nn.utils.clip_grad_norm_(module.parameters(), 1.0)
    opt.step()
    return time.perf_counter() - t0


def bench_throughput(batches: int | None, threads: int = 2) -> list[dict]:
    torch.set_num_threads(threads)
    rows = []
    for name, over in (
        ("ULSG, indoor", ["experiment=indoor", "model=ulsg"]),
        ("IR-ULSG, tunnel", ["experiment=tunnel", "model=ir_ulsg"]),
    ):
        cfg, dm, module, opt = train_setup(over)
        module.train()
        loader = dm.train_dataloader()
        n_total = len(loader)
        for path in ("fast", "before"):
            module.model.measurement.net.fast = path == "fast"
            limit = batches if path == "fast" else max(2, (batches or n_total) // 5)
            times, steps, t_data = [], 0, 0.0
            it = iter(loader)
            t_prev = time.perf_counter()
            for i in range(min(limit or n_total, n_total)):
                batch = next(it)
                t_data += time.perf_counter() - t_prev
                dt = train_batch(module, opt, batch)
                t_prev = time.perf_counter()
                if i or limit == 1:  # the first batch warms up allocators
                    times.append(dt)
                    steps += batch["ranges"].shape[0] * batch["ranges"].shape[1]
            per_batch = float(np.mean(times))
            windows = len(loader.dataset)
            row = {
                "run": name,
                "path": path,
                "batches": len(times),
                "batch": f"{cfg.windows.batch_size} x {cfg.windows.window}",
                "steps_per_s": steps / float(np.sum(times)),
                "ms_per_batch": per_batch * 1e3,
                "p50_batch": pct(np.array(times) * 1e3, 50),
                "epoch_s": per_batch * n_total + t_data / max(len(times), 1) * n_total,
                "epoch_steps": windows * cfg.windows.window,
                "distinct_steps": sum(len(p["ranges"]) for p in loader.dataset.prepared),
                "n_batches": n_total,
                "load": load(),
            }
            rows.append(row)
            print(row, flush=True)
        module.model.measurement.net.fast = True
    return rows


def write_throughput(rows: list[dict]) -> None:
    lines = [
        "| run | code path | batch (windows x steps) | timed batches | time steps/s "
        "| mean ms/batch | p50 ms/batch | batches/epoch | epoch (extrapolated) [s] "
        "| target | load avg 1/5/15 min |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---|---|",
    ]
    for r in rows:
        tgt = "<= 60 s" if r["run"].endswith("indoor") and r["path"] == "fast" else ""
        if tgt:
            tgt += " (met)" if r["epoch_s"] <= 60 else " (missed)"
        lines.append(
            f"| {r['run']} | {r['path']} | {r['batch']} | {r['batches']} "
            f"| {r['steps_per_s']:,.0f} | {r['ms_per_batch']:.0f} | {r['p50_batch']:.0f} "
            f"| {r['n_batches']} | {r['epoch_s']:.1f} | {tgt} | {r['load']} |"
        )
    extra = ", ".join(
        f"{r['run']}: {r['distinct_steps']:,} distinct steps, {r['epoch_steps']:,} window steps"
        for r in rows
        if r["path"] == "fast" and r["distinct_steps"]
    )
    update_section(
        "Training throughput",
        "`python bench/models.py --part throughput`: the default training windows of each "
        "experiment (augmentations, forward, combined loss, backward, gradient clipping, AdamW "
        "step; no Lightning loop, no logging), two torch threads. time steps/s = windows x "
        "window length per second; epoch = batches per epoch x mean time per batch, data "
        "loading included. fast: this code; before: the PyG modules (fewer batches). "
        f"{extra}. Machine: {machine()}.\n\n" + "\n".join(lines),
    )


# ------------------------------------------------------------------------------- scaling
def synthetic_scene(A: int, M: int, T: int, seed: int = 0):
    """A planar body moving inside a ring of A anchors, M tags, every range measured."""
    from nrio.data.sequence import Meta, Sequence

    rng = np.random.default_rng(seed)
    ang = np.linspace(0, 2 * np.pi, A, endpoint=False)
    rad = 5.0 + rng.uniform(-0.5, 0.5, A)
    anchors = np.stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(0.5, 2.5, A)], -1)
    tags = np.stack(
        [0.3 * np.cos(np.arange(M) * 2.4), 0.3 * np.sin(np.arange(M) * 2.4), np.zeros(M)], -1
    )
    t = np.arange(T) * 0.05
    yaw = 0.3 * t
    gt = np.zeros((T, 7))
    gt[:, 0], gt[:, 1], gt[:, 2] = 2 * np.cos(0.2 * t), 2 * np.sin(0.2 * t), 1.0
    gt[:, 5], gt[:, 6] = np.sin(yaw / 2), np.cos(yaw / 2)
    q = tag_positions_w(gt, tags)
    d = np.linalg.norm(q[:, :, None] - anchors[None, None], axis=-1)
    ranges = d + 0.02 * rng.standard_normal(d.shape)
    mask = np.ones(d.shape, dtype=bool)
    return Sequence(
        name=f"ring{A}x{M}",
        anchor_ids=[f"a{i}" for i in range(A)],
        tag_ids=[f"t{i}" for i in range(M)],
        t=t,
        anchors_w=anchors,
        tags_b=tags,
        ranges=ranges,
        mask=mask,
        gt_t=t,
        gt=gt,
        meta=Meta(planar=True, height=1.0),
    )


def train_cost(model, seq, B: int = 32, K: int = 16, repeats: int = 3) -> float:
    """Seconds of forward + backward of a rollout of B windows x K steps."""
    from nrio.training.prepare import prepare_sequence

    prep = prepare_sequence(seq, {"residual": "squared"})
    batch = {k: prep[k][None].expand(B, *prep[k].shape).contiguous() for k in prep_static()}
    for k in ("n_center", "n_rot", "ranges", "mask", "uls_pos_w", "uls_valid", "uls_R_w"):
        batch[k] = torch.stack([prep[k][i : i + K] for i in range(B)])
    model.train()
    best = np.inf
    for _ in range(repeats):
        state = model.initial_state(prep["gt_p_w"][:B].clone(), prep["gt_R_w"][:B].clone())
        t0 = time.perf_counter()
        out = model.rollout(batch, state)
        out["p_w"].square().sum().backward()
        best = min(best, time.perf_counter() - t0)
    model.zero_grad(set_to_none=True)
    return best


def prep_static():
    from nrio.models.fusion import STATIC_INPUTS

    return STATIC_INPUTS


def bench_scaling(quick: bool) -> list[dict]:
    rows = []
    anchors = (4, 8, 16, 32, 64)
    tags = (1, 2, 4, 8)
    grid = [(A, 3) for A in anchors] + [(8, M) for M in tags if M != 3]
    for A, M in grid:
        seq = synthetic_scene(A, M, T=400 if quick else 700)
        model, uls = make_model("indoor", "ulsg")
        torch.set_num_threads(1)
        lat = time_localizer(model, seq, uls, repeats=2 if quick else 3, from_gt=True)
        cost = train_cost(model, seq)  # one thread too: two spin badly on a busy machine
        rows.append(
            {
                "A": A,
                "M": M,
                "ranges": A * M,
                "best_p50": lat["best_p50"],
                "p50": lat["p50"],
                "train_ms": cost * 1e3,
                "load": load(),
            }
        )
        print(rows[-1], flush=True)
    return rows


def write_scaling(rows: list[dict]) -> None:
    def fit(sub):
        x = np.array([r["ranges"] for r in sub], dtype=float)
        out = []
        for key in ("best_p50", "train_ms"):
            y = np.array([r[key] for r in sub])
            slope, icpt = np.polyfit(x, y, 1)
            out.append(f"{key}: {icpt:.3f} + {slope * 1e3:.2f}e-3 x ranges ms")
        return "; ".join(out)

    lines = [
        "| anchors | tags | ranges/step | Localizer p50 [ms] | best-of p50 [ms] "
        "| training fwd+bwd, 32 x 16 steps [ms] | per window step [ms] | load avg 1/5/15 min |",
        "|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in sorted(rows, key=lambda r: (r["M"] != 3, r["M"], r["A"])):
        lines.append(
            f"| {r['A']} | {r['M']} | {r['ranges']} | {r['p50']:.3f} | {r['best_p50']:.3f} "
            f"| {r['train_ms']:.0f} | {r['train_ms'] / (32 * 16):.3f} | {r['load']} |"
        )
    by_a = [r for r in rows if r["M"] == 3]
    by_m = [r for r in rows if r["A"] == 8]
    update_section(
        "Scaling with anchors and tags",
        "`python bench/models.py --part scaling`: ULSG (untrained) on synthetic planar scenes "
        "(a ring of A anchors, M tags, every range measured). Localizer: one thread, >= 500 "
        "steps after warm-up, best of replays; training: forward + backward of a rollout of "
        "32 windows x 16 steps, one thread (two threads spin on this shared machine), best of "
        "3; the Localizer starts from the true first pose (with one tag ULS has no heading). "
        "Linear fits against the number of "
        f"ranges: over anchors (3 tags) {fit(by_a)}; over tags (8 anchors) {fit(by_m)}. "
        f"Machine: {machine()}.\n\n" + "\n".join(lines),
    )


# -------------------------------------------------------------------------------- memory
def bench_memory(batches: int) -> dict:
    run_dir = tempfile.mkdtemp(prefix="nrio_bench_mem_")
    cmd = [
        sys.executable,
        "-c",
        "from nrio.cli.train import main; main()",
        f"hydra.run.dir={run_dir}",
        "trainer.max_epochs=1",
        f"trainer.limit_train_batches={batches}",
        "trainer.enable_progress_bar=false",
    ]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode:
        print(proc.stdout[-3000:], proc.stderr[-3000:])
        raise SystemExit(f"nrio-train failed ({proc.returncode})")
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024**2  # KiB -> GiB
    row = {"batches": batches, "peak_gib": peak, "wall_s": wall, "load": load()}
    print(row, flush=True)
    return row


def write_memory(r: dict) -> None:
    met = "met" if r["peak_gib"] <= 4 else "missed"
    update_section(
        "Peak memory of nrio-train",
        "`python bench/models.py --part memory`: `nrio-train` with its defaults "
        "(experiment=indoor model=ulsg: 32 windows x 32 steps, validation windows of 500 "
        "steps, then the online evaluation on val and test and the baselines), one epoch "
        f"of {r['batches']} training batches; peak resident set size of the process "
        f"(ru_maxrss). Peak **{r['peak_gib']:.2f} GiB** (target <= 4 GB: {met}); "
        f"{r['wall_s']:.0f} s wall; load average {r['load']}. Machine: {machine()}.",
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--part", default="latency,throughput,scaling,memory")
    ap.add_argument("--quick", action="store_true", help="fewer steps and batches (no write)")
    ap.add_argument("--repeats", type=int, default=3, help="latency replays (best-of)")
    ap.add_argument("--batches", type=int, default=30, help="timed training batches per run")
    ap.add_argument("--memory-batches", type=int, default=40)
    args = ap.parse_args()
    parts = args.part.split(",")
    write = not args.quick
    print(machine(), "load", load())
    if "latency" in parts:
        rows = bench_latency(args.repeats if write else 1, args.quick)
        if write:
            write_latency(rows, args.repeats)
    if "throughput" in parts:
        rows = bench_throughput(3 if args.quick else args.batches)
        if write:
            write_throughput(rows)
    if "scaling" in parts:
        rows = bench_scaling(args.quick)
        if write:
            write_scaling(rows)
    if "memory" in parts:
        r = bench_memory(3 if args.quick else args.memory_batches)
        if write:
            write_memory(r)


if __name__ == "__main__":
    main()
