"""The audited fast lane's rules, once: pure functions over plain data.

A person verifies a uniform random sample of an iteration's confident, undecided alignments (the
audit). From the audit's verdicts alone, `choose_threshold` picks the lowest confidence above which
every undecided item may be accepted without a person, while an exact one-sided 95% upper bound of the
error rate of exactly those items (the ones nobody looked at) stays at most `max_error`.

The bound is finite-population (hypergeometric): above a threshold t the population holds N_t items,
the audit saw n_t of them, a uniform random subset, with k_t errors. The largest total K_t of errors
still compatible at 95% (P(X <= k_t | N_t, K_t, n_t) > 5%) leaves at most K_t - k_t errors among the
N_t - n_t items accepted without a person: that share is the bound. The guarantee comes from the
random sample, not from how well the confidence is calibrated, so it holds on data unlike ours; a
confidence that ranks well only makes the accepted share larger. (The binomial Clopper-Pearson bound,
`clopper_pearson_upper`, is the same bound for an infinite population; `min_audited` uses it to say how
many verdicts any bound needs, about 3 / max_error.)

Several thresholds are tested on the same verdicts, so the search is a fixed-sequence test: the
candidate thresholds are the audited items' own confidences, ordered from the highest down before any
verdict is looked at, starting at the first where an error-free audit could pass at all, and the search
stops at the first that fails. Every hypothesis passed on the way is then rejected at the full 5% level
(Hsu and Berger's fixed-sequence procedure), so the chosen one keeps its 95%.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import beta, hypergeom

from every9d.errors import InputError
from every9d.loop.policy import SECOND_OPINION_REASON

LEVEL = 0.95  # the one-sided confidence of every bound
DEFAULT_MAX_ERROR = 0.02


def clopper_pearson_upper(errors: int, n: int, level: float = LEVEL) -> float:
    """The exact one-sided upper confidence bound of a binomial error rate after `errors` in `n` draws:
    the rate p at which P(X <= errors | n, p) = 1 - level (1.0 when every draw was an error)."""
    if n <= 0 or not 0 <= errors <= n:
        raise InputError(f"Clopper-Pearson bound: expected 0 <= errors <= n and n >= 1, got {errors} of {n}")
    if errors == n:
        return 1.0
    return float(beta.ppf(level, errors + 1, n - errors))


def min_audited(max_error: float, level: float = LEVEL) -> int:
    """The fewest verdicts whose bound can be at most `max_error` (all of them right): the smallest n
    with 1 - (1 - level)^(1/n) <= max_error (about 3 / max_error at 95%)."""
    if not 0 < max_error < 1:
        raise InputError(f"max error: expected a rate between 0 and 1, got {max_error}")
    n = int(np.ceil(np.log(1 - level) / np.log(1 - max_error)))
    while n > 1 and clopper_pearson_upper(0, n - 1, level) <= max_error:  # guard the log's rounding
        n -= 1
    while clopper_pearson_upper(0, n, level) > max_error:
        n += 1
    return n


def remainder_errors_upper(errors: int, audited: int, population: int, level: float = LEVEL) -> int:
    """The exact one-sided upper confidence bound of the number of errors among the population's items
    that were not audited, after `errors` in a uniform random sample of `audited` of its `population`
    items: K - errors for the largest total K with P(X <= errors | population, K, audited) > 1 - level
    (X hypergeometric)."""
    N, n, k = int(population), int(audited), int(errors)
    if not 0 <= k <= n <= N or N < 1:
        raise InputError(f"remainder bound: expected 0 <= errors <= audited <= population, got {k}, {n}, {N}")
    lo, hi = k, N - (n - k)  # K >= k errors seen; at most N - (n - k) (the n - k right ones are right)
    alpha = 1 - level
    # P(X <= k) falls as K grows, and is 1 at K = k: the largest K where it is still above alpha, found by
    # narrowing [lo, hi] on grids of up to 257 values (one vectorised call each, a few calls in all)
    while lo < hi:
        grid = np.unique(np.linspace(lo, hi, min(hi - lo + 1, 257)).round().astype(np.int64))
        ok = hypergeom.cdf(k, N, grid, n) > alpha
        j = int(np.flatnonzero(ok)[-1])  # grid[0] = lo passes
        if j == len(grid) - 1:
            return int(grid[j]) - k
        lo, hi = int(grid[j]), int(grid[j + 1]) - 1
    return lo - k


def remainder_upper(errors: int, audited: int, population: int, level: float = LEVEL) -> float:
    """`remainder_errors_upper` as a share of the unaudited items (0.0 when nothing is left)."""
    rest = int(population) - int(audited)
    return remainder_errors_upper(errors, audited, population, level) / rest if rest > 0 else 0.0


def audit_error(decision: str, reason: str | None) -> bool:
    """Whether an audit verdict says the shown pose would have been wrong to accept without a person:
    anything but an acceptance of the shown pose (a skip, a filter, or an acceptance of the second
    opinion, which means the shown one was wrong)."""
    return not (decision == "accept" and reason != SECOND_OPINION_REASON)


@dataclass(frozen=True)
class ThresholdTest:
    """One step of the fixed sequence: the threshold, the population's items at or above it, the audited
    verdicts among them, and the bound of the error rate of the rest (the items accepted without a person)."""

    threshold: float
    population: int
    audited: int
    errors: int
    bound: float

    def passed(self, max_error: float) -> bool:
        return self.bound <= max_error


@dataclass(frozen=True)
class ThresholdChoice:
    """What the search found. `threshold` is None when no step passed (nothing may be accepted).
    `tests` are the steps taken, the last one failed unless every step passed. `more_needed` is how
    many further right verdicts at or above the first failed step's threshold would let it pass
    (None when every step passed)."""

    max_error: float
    threshold: float | None
    bound: float | None
    audited: int
    errors: int
    tests: tuple[ThresholdTest, ...]
    more_needed: int | None

    @property
    def failed(self) -> ThresholdTest | None:
        return self.tests[-1] if self.tests and not self.tests[-1].passed(self.max_error) else None


def more_right_verdicts(errors: int, audited: int, population: int, max_error: float, level: float = LEVEL) -> int:
    """The fewest extra right verdicts m (drawn from the unaudited items at or above the threshold) with
    remainder_upper(errors, audited + m, population) <= max_error (auditing all of them always passes)."""
    lo, hi = 0, population - audited
    while lo < hi:  # the bound falls as right verdicts are added: bisect
        mid = (lo + hi) // 2
        if remainder_upper(errors, audited + mid, population, level) <= max_error:
            hi = mid
        else:
            lo = mid + 1
    return lo


def choose_threshold(
    audited: Sequence[tuple[float, bool]],
    population: Sequence[float],
    max_error: float = DEFAULT_MAX_ERROR,
    level: float = LEVEL,
    accepting: Sequence[float] | None = None,
) -> ThresholdChoice:
    """The lowest audited confidence t at which the audited verdicts at or above t bound the error rate of
    the items accepted at or above t by max_error, searched as a fixed sequence (module doc). `audited`
    holds one (confidence, is_error) per audited item (the uniform sample's verdicts, every one of them);
    `population` the confidence of every item of the population, audited ones included; `accepting` the
    confidences of the unaudited items that would be accepted (default: all of them). Where people
    decided some meanwhile, the bound of the errors among all unaudited items is spread over fewer: the
    rate bound of what is accepted stays exact (every possible error could sit there)."""
    if not 0 < max_error < 1:
        raise InputError(f"max error: expected a rate between 0 and 1, got {max_error}")
    conf = np.asarray([c for c, _ in audited], dtype=np.float64)
    err = np.asarray([bool(e) for _, e in audited], dtype=bool)
    pop = np.sort(np.asarray(population, dtype=np.float64))
    if not np.all(np.isfinite(conf)) or not np.all(np.isfinite(pop)):
        raise InputError("audit: every item needs a finite confidence")
    if len(pop) < len(conf):
        raise InputError(f"audit: {len(conf)} audited items but a population of {len(pop)}")
    acc = None if accepting is None else np.sort(np.asarray(accepting, dtype=np.float64))
    order = np.argsort(-conf, kind="stable")
    conf, err = conf[order], err[order]

    def accepted(n: int, N: int, t: float) -> int:
        return N - n if acc is None else int(len(acc) - np.searchsorted(acc, t, side="left"))

    def bound(k: int, n: int, N: int, t: float) -> float:
        m = accepted(n, N, t)
        return remainder_errors_upper(k, n, N, level) / m if m > 0 else 0.0

    cum_err = np.cumsum(err)
    tests: list[ThresholdTest] = []
    chosen: ThresholdTest | None = None
    started = False
    for j in range(len(conf)):
        if j + 1 < len(conf) and conf[j + 1] == conf[j]:
            continue  # a tie: the threshold takes every item of that confidence
        t, n = float(conf[j]), j + 1
        N = int(len(pop) - np.searchsorted(pop, t, side="left"))  # population items with confidence >= t
        # the sequence starts where an error-free audit could pass (decided by the confidences alone)
        # (a threshold with nothing left to accept passes vacuously: it cannot start the sequence)
        if not started and (accepted(n, N, t) == 0 or bound(0, n, N, t) > max_error):
            continue
        started = True
        step = ThresholdTest(t, N, n, int(cum_err[j]), bound(int(cum_err[j]), n, N, t))
        tests.append(step)
        if not step.passed(max_error):
            break
        chosen = step
    failed = tests[-1] if tests and not tests[-1].passed(max_error) else None
    more = None
    if failed is not None:
        more = more_right_verdicts(failed.errors, failed.audited, failed.population, max_error, level)
    elif not tests:  # too few audited: even the widest threshold cannot pass error-free yet
        if len(conf):
            t = float(conf[-1])
            N = int(len(pop) - np.searchsorted(pop, t, side="left"))
            more = more_right_verdicts(0, len(conf), N, max_error, level)
        else:
            more = min_audited(max_error, level)
    return ThresholdChoice(
        max_error,
        None if chosen is None else chosen.threshold,
        None if chosen is None else chosen.bound,
        0 if chosen is None else chosen.audited,
        0 if chosen is None else chosen.errors,
        tuple(tests),
        more,
    )


def audit_order(video_ids: Sequence[str], seed: int) -> list[str]:
    """A uniform random permutation of the audit's population (given in a fixed order): the first N of
    it are the audit sample of size N, so a later, larger sample extends the first and stays uniform."""
    rng = np.random.default_rng(int(seed))
    return [video_ids[i] for i in rng.permutation(len(video_ids))]
