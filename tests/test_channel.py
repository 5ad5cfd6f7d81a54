"""Gilbert-Elliott channel: closed forms, exact block-loss law, sampler, netem convention."""

import numpy as np
import pytest
from scipy import stats

from sgi.errors import ChannelError
from sgi.transport.channel import GilbertElliott

#: A channel with losses in both states and bursts that are not 1/r.
GENERAL = GilbertElliott(p=0.05, r=0.3, k=0.98, h=0.25)
BURSTY = GilbertElliott.from_loss_and_burst(0.12, 3.0)


def chi_square(counts, pmf, blocks, min_expected=5.0):
    """Pearson statistic and degrees of freedom, pooling the sparse tail bins."""
    expected = blocks * pmf
    keep = expected >= min_expected
    obs = np.append(counts[keep], counts[~keep].sum())
    exp = np.append(expected[keep], expected[~keep].sum())
    if exp[-1] < min_expected:  # pool the leftover tail into the last kept bin
        obs[-2] += obs[-1]
        exp[-2] += exp[-1]
        obs, exp = obs[:-1], exp[:-1]
    return float(((obs - exp) ** 2 / exp).sum()), obs.size - 1


def run_length_mean_by_matrix(ch):
    """Mean loss-run length from the run-length law: sum_j P(run length >= j)."""
    t = ch.transition_matrix
    ell = ch.loss_probabilities
    start = ch.stationary * (1 - ell) @ t * ell  # not lost, then lost: a run starts
    survive = t * ell[None, :]  # one more loss
    return float(start @ np.linalg.solve(np.eye(2) - survive, np.ones(2)) / start.sum())


def test_stationary_law_is_invariant():
    for ch in (GENERAL, BURSTY):
        pi = ch.stationary
        assert pi.sum() == pytest.approx(1.0)
        assert np.allclose(pi @ ch.transition_matrix, pi, atol=1e-15)
        assert ch.loss_rate == pytest.approx(pi[0] * (1 - ch.k) + pi[1] * (1 - ch.h))


def test_simple_gilbert_mean_burst_is_one_over_r():
    ch = GilbertElliott(p=0.1, r=0.25)
    assert ch.mean_burst_length == pytest.approx(4.0)
    assert ch.loss_rate == pytest.approx(0.1 / 0.35)


@pytest.mark.parametrize("seed", range(5))
def test_mean_burst_equals_run_length_sum(seed):
    rng = np.random.default_rng(seed)
    p, r = rng.uniform(0.01, 0.9, 2)
    k, h = rng.uniform(0.5, 1.0), rng.uniform(0.0, 0.6)
    ch = GilbertElliott(p=p, r=r, k=k, h=h)
    assert ch.mean_burst_length == pytest.approx(run_length_mean_by_matrix(ch), rel=1e-12)


def test_mean_burst_matches_sampled_runs():
    rng = np.random.default_rng(11)
    n, blocks = 2000, 200
    for ch in (GENERAL, BURSTY):
        lost = ch.sample_losses(rng, n, blocks)
        starts = lost[:, 0].sum() + (lost[:, 1:] & ~lost[:, :-1]).sum()
        # ~2e4 runs per channel: relative standard error about 1.5%, so 6% is > 4 sigma.
        assert lost.sum() / starts == pytest.approx(ch.mean_burst_length, rel=0.06)
        assert lost.mean() == pytest.approx(ch.loss_rate, rel=0.05)
    # The general channel's bursts are really not 1/r, so the check above has teeth.
    assert abs(GENERAL.mean_burst_length - 1 / GENERAL.r) > 1.0


@pytest.mark.parametrize(
    ("loss", "burst", "h"), [(0.02, 2.0, 0.0), (0.2, 2.0, 0.0), (0.12, 5, 0.1)]
)
def test_from_loss_and_burst_round_trip(loss, burst, h):
    ch = GilbertElliott.from_loss_and_burst(loss, burst, h=h)
    assert ch.k == 1.0 and ch.h == h
    assert ch.loss_rate == pytest.approx(loss, rel=1e-12)
    assert ch.mean_burst_length == pytest.approx(burst, rel=1e-12)


def test_from_loss_and_burst_rejects_impossible_channels():
    with pytest.raises(ChannelError, match="below 1 packet"):
        GilbertElliott.from_loss_and_burst(0.1, 0.5)
    with pytest.raises(ChannelError, match="needs p ="):
        GilbertElliott.from_loss_and_burst(0.6, 1.0)  # r = 1 and p = 1.5
    with pytest.raises(ChannelError, match="at most"):
        GilbertElliott.from_loss_and_burst(0.1, 5.0, h=0.5)
    with pytest.raises(ChannelError, match="must be in"):
        GilbertElliott(p=1.2, r=0.1)
    with pytest.raises(ChannelError, match="never changes state"):
        GilbertElliott(p=0.0, r=0.0)


def test_pmf_is_a_law_with_the_stationary_mean():
    for ch in (GENERAL, BURSTY):
        for n in (0, 1, 7, 64, 255):
            pmf = ch.loss_pmf(n)
            assert pmf.shape == (n + 1,)
            assert np.all(pmf >= 0)
            assert pmf.sum() == pytest.approx(1.0, abs=1e-12)
            assert pmf @ np.arange(n + 1) == pytest.approx(n * ch.loss_rate, rel=1e-12, abs=1e-15)
    # Started off the stationary law the mean is different (so the test above can fail).
    good_start = BURSTY.loss_pmf(10, initial=np.array([1.0, 0.0]))
    assert good_start @ np.arange(11) < 10 * BURSTY.loss_rate - 0.05


def test_pmf_variance_matches_pair_correlations():
    # Var(sum L_t) = n P(L)(1-P(L)) + 2 sum_{d=1}^{n-1} (n-d) Cov(L_0, L_d),
    # Cov(L_0, L_d) = pi diag(l) T^d l - P(L)^2: an independent closed form.
    ch, n = GENERAL, 30
    ell, t, q = ch.loss_probabilities, ch.transition_matrix, ch.loss_rate
    cov = [ch.stationary * ell @ np.linalg.matrix_power(t, d) @ ell - q * q for d in range(1, n)]
    variance = n * q * (1 - q) + 2 * sum((n - d) * c for d, c in zip(range(1, n), cov, strict=True))
    pmf = ch.loss_pmf(n)
    m = np.arange(n + 1)
    assert pmf @ m**2 - (pmf @ m) ** 2 == pytest.approx(variance, rel=1e-10)


@pytest.mark.parametrize("n", [1, 10, 64])
def test_bernoulli_special_cases_are_binomial(n):
    m = np.arange(n + 1)
    # Memoryless state (p + r = 1): each packet independently bad with prob p.
    memoryless = GilbertElliott(p=0.3, r=0.7, k=0.9, h=0.4)
    q = 0.7 * 0.1 + 0.3 * 0.6
    assert memoryless.loss_rate == pytest.approx(q)
    assert np.allclose(memoryless.loss_pmf(n), stats.binom.pmf(m, n, q), atol=1e-14, rtol=1e-10)
    # Same loss probability in both states: the state does not matter.
    same = GilbertElliott(p=0.01, r=0.05, k=0.85, h=0.85)
    assert np.allclose(same.loss_pmf(n), stats.binom.pmf(m, n, 0.15), atol=1e-14, rtol=1e-10)


@pytest.mark.parametrize(
    ("ch", "initial"),
    [(GENERAL, None), (BURSTY, None), (BURSTY, "netem")],
)
def test_pmf_matches_the_sampler_on_100k_blocks(ch, initial):
    n, blocks = 20, 100_000
    law = ch.netem_initial if initial == "netem" else None
    rng = np.random.default_rng(2009)
    lost = ch.sample_losses(rng, n, blocks, initial=law)
    counts = np.bincount(lost.sum(axis=1), minlength=n + 1).astype(float)
    pmf = ch.loss_pmf(n, initial=law)
    statistic, dof = chi_square(counts, pmf, blocks)
    # At the 1e-4 level a correct pmf fails this one seed with probability 1e-4.
    assert statistic < stats.chi2.ppf(1 - 1e-4, dof), (statistic, dof)
    # Per m: within 5 binomial standard deviations.
    sigma = np.sqrt(pmf * (1 - pmf) / blocks)
    assert np.all(np.abs(counts / blocks - pmf) <= 5 * sigma + 1e-12)
    # Power: the binomial law with the same mean (ignoring the bursts) is rejected.
    binomial = stats.binom.pmf(np.arange(n + 1), n, pmf @ np.arange(n + 1) / n)
    wrong, wrong_dof = chi_square(counts, binomial, blocks)
    assert wrong > stats.chi2.ppf(1 - 1e-4, wrong_dof)


def test_sampler_is_reproducible_and_shaped():
    a = BURSTY.sample_losses(np.random.default_rng(5), 64, 3)
    b = BURSTY.sample_losses(np.random.default_rng(5), 64, 3)
    assert a.shape == (3, 64) and a.dtype == bool
    assert np.array_equal(a, b)
    assert BURSTY.sample_losses(np.random.default_rng(5), 0, 4).shape == (4, 0)


def test_netem_convention_round_trip():
    ch = GilbertElliott.parse_netem("loss gemodel 1% 10% 70% 0.1%")
    assert ch.p == pytest.approx(0.01)
    assert ch.r == pytest.approx(0.10)
    assert ch.h == pytest.approx(0.30)  # 1-h = 70%: bad-state loss probability
    assert ch.k == pytest.approx(0.999)  # 1-k = 0.1%: good-state loss probability
    assert ch.netem_args() == pytest.approx((1.0, 10.0, 70.0, 0.1))
    for original in (ch, GENERAL, BURSTY):
        back = GilbertElliott.parse_netem(original.netem())
        assert (back.p, back.r, back.k, back.h) == pytest.approx(
            (original.p, original.r, original.k, original.h), rel=1e-11, abs=1e-14
        )
        again = GilbertElliott.from_netem(*original.netem_args())
        assert (again.p, again.r, again.k, again.h) == pytest.approx(
            (original.p, original.r, original.k, original.h), rel=1e-12, abs=1e-15
        )


def test_netem_defaults_are_iproute2s():
    ch = GilbertElliott.parse_netem("gemodel 5")
    assert (ch.p, ch.r, ch.k, ch.h) == pytest.approx((0.05, 0.95, 1.0, 0.0))
    assert BURSTY.netem().startswith("loss gemodel ")
    assert GilbertElliott(p=0.125, r=0.5).netem() == "loss gemodel 12.5% 50% 100% 0%"
    for bad in ("loss random 5%", "gemodel", "gemodel 1% 2% 3% 4% 5%", "gemodel 120%"):
        with pytest.raises(ChannelError):
            GilbertElliott.parse_netem(bad)
