"""The audited fast lane's statistics (`every9d.loop.audit`): the exact bounds, the fixed-sequence
threshold search, and the guarantee itself, checked by simulation on populations of known error rate."""

import numpy as np
import pytest
from scipy.stats import binom

from every9d.errors import InputError
from every9d.loop.audit import (
    audit_error,
    audit_order,
    choose_threshold,
    clopper_pearson_upper,
    min_audited,
    more_right_verdicts,
    remainder_errors_upper,
    remainder_upper,
)
from every9d.loop.policy import SECOND_OPINION_REASON


@pytest.mark.parametrize("n", [1, 5, 30, 200])
def test_the_bound_with_no_error_is_the_closed_form(n):
    assert clopper_pearson_upper(0, n) == pytest.approx(1 - 0.05 ** (1 / n), rel=1e-9)


@pytest.mark.parametrize("k,n", [(1, 10), (3, 40), (7, 150), (20, 60)])
def test_the_bound_is_where_the_binomial_tail_is_five_percent(k, n):
    # an independent definition: P(X <= k | n, p_upper) = 0.05, and any smaller p gives a larger tail
    p = clopper_pearson_upper(k, n)
    assert binom.cdf(k, n, p) == pytest.approx(0.05, abs=1e-9)
    assert binom.cdf(k, n, p * 0.99) > 0.05
    assert clopper_pearson_upper(k, n + 10) < p < clopper_pearson_upper(k + 1, n)
    assert clopper_pearson_upper(n, n) == 1.0


def test_bad_counts_are_refused():
    for k, n in ((1, 0), (-1, 5), (6, 5)):
        with pytest.raises(InputError, match="Clopper-Pearson"):
            clopper_pearson_upper(k, n)
    with pytest.raises(InputError, match="max error"):
        min_audited(0.0)


def test_the_fewest_verdicts_that_can_pass():
    # the rule of three: about 3 / E right verdicts, exactly the smallest n whose bound is <= E
    for E, n in ((0.05, 59), (0.02, 149), (0.1, 29)):
        assert min_audited(E) == n
        assert clopper_pearson_upper(0, n) <= E < clopper_pearson_upper(0, n - 1)


def test_the_remainder_bound_is_the_largest_compatible_error_count():
    from scipy.stats import hypergeom

    for k, n, N in ((0, 59, 100), (2, 80, 300), (0, 10, 10), (3, 30, 31), (1, 200, 5000)):
        got = remainder_errors_upper(k, n, N)
        # brute force over every total K of errors: the largest with P(X <= k) > 5%
        K = max(K for K in range(k, N - (n - k) + 1) if hypergeom(N, K, n).cdf(k) > 0.05)
        assert got == K - k
    assert remainder_upper(0, 10, 10) == 0.0  # everything audited: nothing is accepted unseen
    # an infinite population: the binomial (Clopper-Pearson) bound
    assert remainder_upper(2, 100, 2_000_000) == pytest.approx(clopper_pearson_upper(2, 100), abs=2e-4)
    with pytest.raises(InputError, match="remainder bound"):
        remainder_upper(3, 2, 10)


def test_more_right_verdicts_is_the_smallest_that_passes():
    for k, n, N, E in ((2, 50, 2000, 0.05), (0, 10, 5000, 0.02), (5, 300, 3000, 0.03)):
        m = more_right_verdicts(k, n, N, E)
        assert remainder_upper(k, n + m, N) <= E
        assert m == 0 or remainder_upper(k, n + m - 1, N) > E
    assert more_right_verdicts(50, 60, 100, 0.01) == 40  # so many errors seen: only auditing everything passes


def test_an_audit_error_is_anything_but_accepting_the_shown_pose():
    assert not audit_error("accept", None) and not audit_error("accept", "median rotation error 3.0 deg <= 30")
    assert audit_error("skip", "pose wrong") and audit_error("filter", "several objects")
    assert audit_error("accept", SECOND_OPINION_REASON)  # the shown pose was wrong: its second opinion was taken


def _fixed_sequence(conf, err, pop, E):
    """An independent, literal reading of the procedure: thresholds at each audited confidence, highest
    first, starting where an error-free audit could pass; stop at the first bound > E; the last passed wins."""
    pairs = sorted(zip(conf, err), key=lambda p: -p[0])
    best, started = None, False
    for t in sorted(set(conf), reverse=True):
        above = [e for c, e in pairs if c >= t]
        N = sum(c >= t for c in pop)
        if not started and (N == len(above) or remainder_upper(0, len(above), N) > E):
            continue  # (no `accepting` here: every unaudited item above t would be accepted)
        started = True
        if remainder_upper(sum(above), len(above), N) > E:
            break
        best = t
    return best


def test_the_threshold_search_matches_a_literal_fixed_sequence():
    rng = np.random.default_rng(0)
    for trial in range(40):
        N = int(rng.integers(200, 3000))
        pop = np.round(rng.random(N), 2 if trial % 3 == 0 else 6)  # some draws with ties
        err_all = rng.random(N) < 0.25 * (1 - pop) ** 2
        sample = rng.choice(N, int(rng.integers(20, min(N, 500))), replace=False)
        conf, err = pop[sample], err_all[sample]
        E = float(rng.choice([0.02, 0.05, 0.1]))
        got = choose_threshold(list(zip(conf.tolist(), err.tolist())), pop.tolist(), E)
        assert got.threshold == _fixed_sequence(conf.tolist(), err.tolist(), pop.tolist(), E), trial
        if got.threshold is not None:
            above = conf >= got.threshold
            assert got.audited == above.sum() and got.errors == err[above].sum()
            n_pop = int((pop >= got.threshold).sum())
            assert got.bound == pytest.approx(remainder_upper(int(err[above].sum()), int(above.sum()), n_pop))


def test_the_search_stops_at_the_first_failure_even_when_a_lower_threshold_would_pass():
    # 100 right verdicts pass at 5%; then errors fail the next steps; far below, so many right verdicts
    # follow that the bound would be under 5% again: fixed-sequence testing must not go there
    conf = np.linspace(1.0, 0.0, 3000)
    err = np.zeros(3000, dtype=bool)
    err[100:103] = True
    pop = np.linspace(1.0, 0.0, 30000)  # the audit is a tenth of the population
    got = choose_threshold(list(zip(conf.tolist(), err.tolist())), pop.tolist(), 0.05)
    assert got.threshold is not None and got.threshold >= conf[102] and got.audited <= 102
    assert remainder_upper(3, 3000, 30000) < 0.05  # the lowest threshold alone would have passed
    assert got.failed is not None and got.failed.errors >= 1 and got.more_needed > 0
    none = choose_threshold([(0.9, False)] * 10, [0.9] * 1000, 0.05)
    assert none.threshold is None and none.tests == ()
    m = none.more_needed  # the right verdicts that would let the widest threshold pass, error-free
    assert remainder_upper(0, 10 + m, 1000) <= 0.05 < remainder_upper(0, 10 + m - 1, 1000) and 40 < m < 60
    # fewer accepted than the unaudited (people decided some meanwhile): the same error count, a larger rate
    full = choose_threshold([(0.9, False)] * 80, [0.9] * 1000, 0.05)
    part = choose_threshold([(0.9, False)] * 80, [0.9] * 1000, 0.05, accepting=[0.9] * 460)
    assert full.threshold == 0.9 and full.bound == pytest.approx(remainder_errors_upper(0, 80, 1000) / 920)
    assert full.bound < 0.05
    assert part.threshold is None and part.tests == ()  # the same errors over 460 accepted: over 5% even error-free
    assert remainder_errors_upper(0, 80, 1000) / 460 > 0.05


def test_the_bound_covers_the_true_error_rate_of_what_is_accepted():
    """The guarantee, simulated: populations whose error rises as the confidence falls (and some whose
    confidence says nothing), uniform audits, auto-acceptance above the chosen threshold. The true error
    rate of the accepted items (the unaudited ones at or above it) exceeds the bound in at most 5% of the
    draws. The same draws with the point estimate in place of the bound miss far more often: the check
    can fail."""
    rng = np.random.default_rng(1)
    misses = naive_misses = chosen = naive_chosen = 0
    draws, E = 240, 0.05
    for d in range(draws):
        N = 3000
        conf = rng.random(N)
        p_err = 0.15 * (1 - conf) if d % 4 else np.full(N, 0.045)  # every fourth: uninformative confidence
        err = rng.random(N) < p_err
        sample = rng.choice(N, 400, replace=False)
        rest = np.setdiff1d(np.arange(N), sample)
        got = choose_threshold(list(zip(conf[sample].tolist(), err[sample].tolist())), conf.tolist(), E)
        if got.threshold is not None:
            chosen += 1
            misses += err[rest[conf[rest] >= got.threshold]].mean() > got.bound
        # the naive rule: the lowest threshold whose audited error share is <= E (at least 20 audited)
        order = np.argsort(-conf[sample])
        share = np.cumsum(err[sample][order]) / np.arange(1, len(sample) + 1)
        ok = np.flatnonzero((share <= E) & (np.arange(1, len(sample) + 1) >= 20))
        if len(ok):
            naive_chosen += 1
            t = conf[sample][order][ok[-1]]
            naive_misses += err[rest[conf[rest] >= t]].mean() > E
    assert chosen >= draws // 4
    assert misses <= 0.05 * draws, (misses, chosen)
    assert naive_misses >= 0.2 * naive_chosen, (naive_misses, naive_chosen)


def test_the_audit_order_is_a_seeded_permutation():
    ids = [f"v{i}" for i in range(50)]
    a, b = audit_order(ids, 3), audit_order(ids, 3)
    assert a == b and sorted(a, key=lambda v: int(v[1:])) == ids and a != ids and audit_order(ids, 4) != a
