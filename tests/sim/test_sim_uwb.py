"""Statistics of the UWB channel: each error component against its configured distribution."""

import numpy as np
import pytest
from scipy import stats

from nrio.sim.scenes import Blockers
from nrio.sim.uwb import (
    NlosParams,
    UwbParams,
    outage_windows,
    random_outages,
    sample_pair_bias,
    simulate_ranges,
)

# Two tags walking along y = 0 from x = -10 to 10; anchors on both sides of a wall at y = 4
# (from x = -20 to 20, full height) and a low box obstacle in front of anchor 4.
ANCHORS = np.array(
    [
        [-8.0, 2.0, 1.0],
        [0.0, -6.0, 2.0],
        [9.0, 1.5, 0.5],  # in the open
        [-5.0, 8.0, 1.5],
        [4.0, 12.0, 2.5],  # behind the wall
        [0.0, -3.0, 1.0],  # behind the box (below its top)
    ]
)
T = 4000


def walk(T=T):
    x = np.linspace(-10, 10, T)
    tags = np.stack(
        [
            np.stack([x, np.zeros(T), np.full(T, 1.0)], -1),
            np.stack([x + 0.3, np.full(T, 0.2), np.full(T, 1.2)], -1),
        ],
        axis=1,
    )
    return tags  # [T, 2, 3]


def scene_blockers():
    b = Blockers()
    b.add_polyline(np.array([[-20.0, 4.0], [20.0, 4.0]]), "wall")
    b.add_polyline(
        np.array([[-1, -1.6], [1, -1.6], [1, -1.4], [-1, -1.4]]), "obstacle", 0.0, 1.5, closed=True
    )
    return b


PARAMS = UwbParams(
    rate=20.0,
    sigma=0.05,
    sigma_per_m=0.01,
    pair_bias_mean=0.1,
    pair_bias_std=0.05,
    nlos={"wall": NlosParams(bias_mean=0.8, loss=0.3), "obstacle": NlosParams(0.4, 0.1)},
    nlos_corr_time=0.0,
    multipath_p_los=0.05,
    multipath_p_nlos=0.2,
    multipath_scale=0.15,
    multipath_dof=3.0,
    multipath_positive=True,
    packet_loss=0.05,
    max_range=100.0,
)


@pytest.fixture(scope="module")
def sim():
    rng = np.random.default_rng(0)
    pb = sample_pair_bias(PARAMS, 2, len(ANCHORS), rng)
    return simulate_ranges(walk(), ANCHORS, PARAMS, pb, rng, scene_blockers())


def test_measured_range_is_the_sum_of_its_components(sim):
    m = sim.mask
    total = sim.true + sim.pair_bias + sim.noise + sim.nlos_bias + sim.multipath_error
    np.testing.assert_allclose(sim.ranges[m], total[m], atol=1e-12)
    assert (sim.ranges[~m] == 0).all()


def test_nlos_exactly_where_a_surface_blocks_the_path(sim):
    tags = walk()
    # The wall y = 4 separates anchors 3 and 4 from every tag; the box (x in [-1, 1],
    # y in [-1.6, -1.4], up to 1.5 m) hides anchor 5 when the path crosses one of its long
    # sides below its top (these steep paths cannot pass through both short sides).
    wall = np.zeros(sim.true.shape, bool)
    wall[:, :, 3:5] = True
    box = np.zeros_like(wall)
    for j in (1, 5):  # the anchors beyond the box (y < -1.6)
        for y in (-1.6, -1.4):
            u = (y - tags[..., 1]) / (ANCHORS[j, 1] - tags[..., 1])
            x = tags[..., 0] + u * (ANCHORS[j, 0] - tags[..., 0])
            z = tags[..., 2] + u * (ANCHORS[j, 2] - tags[..., 2])
            box[:, :, j] |= (np.abs(x) <= 1) & (z <= 1.5)
    np.testing.assert_array_equal(sim.blocked_by[..., 0], wall)
    np.testing.assert_array_equal(sim.blocked_by[..., 1], box)
    assert box[:, :, 5].any() and not box[:, :, 5].all()
    np.testing.assert_array_equal(sim.nlos, wall | box)
    assert (sim.nlos_bias[~sim.nlos] == 0).all()


def test_los_errors_are_gaussian_with_distance_dependent_sigma(sim):
    los = ~sim.nlos & ~sim.multipath & sim.mask
    err = sim.ranges - sim.true - sim.pair_bias  # measured errors, bias removed
    z = err[los] / PARAMS.sigma_at(sim.true[los])
    assert stats.kstest(z, "norm").pvalue > 1e-3
    assert abs(z.mean()) < 0.05 and abs(z.std() - 1) < 0.03
    # The spread really grows with distance: near vs far bins, each close to sigma(d).
    d = sim.true[los]
    for lo, hi in ((2, 6), (10, 14)):
        sel = (d >= lo) & (d < hi)
        expected = np.sqrt(np.mean(PARAMS.sigma_at(d[sel]) ** 2))
        assert abs(err[los][sel].std() / expected - 1) < 0.05
    assert PARAMS.sigma_at(np.array([12.0]))[0] > 2 * PARAMS.sigma_at(np.array([2.0]))[0]


def test_pair_bias_is_constant_per_pair_and_normal_over_pairs(sim):
    assert (sim.pair_bias == sim.pair_bias[:1]).all()
    pb = sample_pair_bias(PARAMS, 300, 300, np.random.default_rng(1))
    assert abs(pb.mean() - 0.1) < 0.002 and abs(pb.std() - 0.05) < 0.002
    assert stats.kstest(pb.ravel(), "norm", args=(0.1, 0.05)).pvalue > 1e-3


@pytest.mark.parametrize("kind, k, mean", [("wall", 0, 0.8), ("obstacle", 1, 0.4)])
def test_nlos_bias_is_exponential_with_the_surface_mean(sim, kind, k, mean):
    sel = sim.blocked_by[..., k] & ~sim.blocked_by[..., 1 - k]
    b = sim.nlos_bias[sel]
    assert len(b) > 500
    assert stats.kstest(b, "expon", args=(0, mean)).pvalue > 1e-3
    assert (b > 0).all()


def test_nlos_bias_is_correlated_in_time_when_asked():
    # 1000 tags behind a wall from one anchor: 1000 independent bias series.
    x = np.linspace(-20, 20, 1000)
    tags = np.broadcast_to(np.stack([x, np.zeros_like(x), np.ones_like(x)], -1), (400, 1000, 3))
    a = np.array([[0.0, 10.0, 1.0]])
    wall = Blockers()
    wall.add_polyline(np.array([[-50.0, 4.0], [50.0, 4.0]]), "wall")

    def series(tau):
        p = UwbParams(rate=20.0, nlos_corr_time=tau, nlos={"wall": NlosParams(0.5, 0.0)})
        s = simulate_ranges(tags, a, p, np.zeros((1000, 1)), np.random.default_rng(2), wall)
        b = s.nlos_bias[:, :, 0]  # [T, pairs]
        # The marginal over independent pairs is the configured exponential at any step.
        for k in (0, 399):
            assert stats.kstest(b[k], "expon", args=(0, 0.5)).pvalue > 1e-3
        return np.corrcoef(b[:-1].ravel(), b[1:].ravel())[0, 1]

    assert abs(series(0.0)) < 0.02
    assert series(2.0) > 0.9  # rho = exp(-1 / (20 * 2)) = 0.975 for the Gaussian copula


def test_multipath_rate_and_heavy_tail(sim):
    for cond, p in ((~sim.nlos, PARAMS.multipath_p_los), (sim.nlos, PARAMS.multipath_p_nlos)):
        n = int(cond.sum())
        rate = sim.multipath[cond].mean()
        assert abs(rate - p) < 4 * np.sqrt(p * (1 - p) / n)
    m = sim.multipath_error[sim.multipath] / PARAMS.multipath_scale
    # |Student-t(dof)| has cdf 2 F(x) - 1.
    half_t = lambda x: 2 * stats.t.cdf(x, PARAMS.multipath_dof) - 1  # noqa: E731
    assert stats.kstest(m, half_t).pvalue > 1e-3
    assert (m >= 0).all()
    # Heavier-tailed than the Gaussian noise: kurtosis of t(3) excursions is large.
    assert stats.kurtosis(np.concatenate([m, -m])) > 3


def test_losses_packet_nlos_and_range():
    tags = walk()
    rng = np.random.default_rng(3)
    p = UwbParams(
        packet_loss=0.05,
        max_range=9.0,
        nlos={"wall": NlosParams(0.8, 0.3), "obstacle": NlosParams(0.4, 0.1)},
    )
    s = simulate_ranges(tags, ANCHORS, p, np.zeros((2, 6)), rng, scene_blockers())
    assert (s.true[s.mask] <= 9.0).all()
    np.testing.assert_array_equal(s.in_range, s.true <= 9.0)
    for cond, q in (
        (s.in_range & ~s.nlos, 0.05),
        (s.in_range & s.blocked_by[..., 0] & ~s.blocked_by[..., 1], 1 - 0.95 * 0.7),
    ):
        n = int(cond.sum())
        lost = 1 - s.mask[cond].mean()
        assert abs(lost - q) < 4 * np.sqrt(q * (1 - q) / n), (lost, q)


def test_unavailable_anchors_are_never_measured(sim):
    avail = np.ones((T, len(ANCHORS)), bool)
    avail[100:200, 1] = False
    s = simulate_ranges(
        walk(), ANCHORS, PARAMS, np.zeros((2, 6)), np.random.default_rng(0), available=avail
    )
    assert not s.mask[100:200, :, 1].any() and s.mask[:100, :, 1].any()


def test_seed_fixes_the_ranges():
    a = simulate_ranges(
        walk(200), ANCHORS, PARAMS, np.zeros((2, 6)), np.random.default_rng(5), scene_blockers()
    )
    b = simulate_ranges(
        walk(200), ANCHORS, PARAMS, np.zeros((2, 6)), np.random.default_rng(5), scene_blockers()
    )
    c = simulate_ranges(
        walk(200), ANCHORS, PARAMS, np.zeros((2, 6)), np.random.default_rng(6), scene_blockers()
    )
    np.testing.assert_array_equal(a.ranges, b.ranges)
    assert not np.array_equal(a.ranges, c.ranges)


def test_random_outages_fraction_and_duration():
    rate = 10.0
    avail = random_outages(
        20000, 36, rate, fraction=0.3, mean_duration=3.0, rng=np.random.default_rng(0)
    )
    assert abs((~avail).mean() - 0.3) < 0.02
    off = ~avail[:, 0]
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, off.astype(int), 0])))[::2] / rate
    assert abs(runs.mean() - 3.0) < 0.5
    assert random_outages(10, 3, rate, 0.0, 3.0, np.random.default_rng(0)).all()


def test_outage_windows_script():
    rate, A = 10.0, 36
    t = np.arange(1800) / rate
    rng = np.random.default_rng(0)
    dist = rng.uniform(5, 80, (len(t), A))
    w = outage_windows(
        t,
        dist,
        40.0,
        count=2,
        duration=10.0,
        fraction=0.5,
        margin=15.0,
        few_duration=3.0,
        few_keep=[1, 2],
        rng=rng,
    )
    starts = np.flatnonzero(np.diff(np.r_[0, w.missing.astype(int)]) == 1)
    assert len(starts) == 2
    assert w.missing.sum() == 2 * 10 * rate
    assert t[w.missing].min() >= 15.0 and t[w.missing].max() <= t[-1] - 15.0
    assert w.available[~w.missing].all()
    in_win = w.missing & ~w.few
    assert ((~w.available[in_win]).sum(axis=1) == 18).all()  # 50 % of all anchors off
    few_counts = w.available[w.few].sum(axis=1)
    assert set(few_counts.tolist()) == {1, 2} and w.few.sum() == 2 * 3 * rate
    # The anchors kept are the nearest in range of the body when the moment starts.
    for k in np.flatnonzero(np.diff(np.r_[0, w.few.astype(int)]) == 1):
        kept = np.flatnonzero(w.available[k])
        assert (dist[k, kept] <= 40.0).all()
        assert dist[k, kept].max() <= np.sort(dist[k])[len(kept) - 1]
    with pytest.raises(ValueError, match="do not fit"):
        outage_windows(t[:100], dist[:100], 40.0, 2, 10.0, 0.5, 15.0, 3.0, [1], rng)
