"""The summaries of metrics.json: the mean and its interval (eval/results.mean_ci)."""

import numpy as np
from scipy import stats

from eval import results as R


def test_interval_matches_the_normal_approximation_and_contains_the_mean():
    rng = np.random.default_rng(0)
    x = rng.uniform(0.2, 0.8, size=50)
    m = R.mean_ci(x, 0.0, 1.0)
    half = stats.norm.ppf(0.975) * x.std(ddof=1) / np.sqrt(len(x))
    assert m["n"] == 50
    np.testing.assert_allclose(m["mean"], x.mean())
    np.testing.assert_allclose(m["ci95"], [x.mean() - half, x.mean() + half], rtol=1e-4)


def test_a_bounded_metric_a_rounding_step_over_its_bound_keeps_a_consistent_interval():
    # the hard paper run's walkthrough coverage: float32 sums of 1.0000000060 in every episode
    # gave a mean over 1 and an interval [1.0000000034, 1.0] that did not contain it
    x = np.full(1000, np.float32(1.0) + np.float32(6e-8), dtype=np.float64)
    assert (x > 1).all()
    m = R.mean_ci(x, 0.0, 1.0)
    assert m["mean"] == 1.0 and m["ci95"] == [1.0, 1.0]
    y = np.concatenate([x[:10], np.full(10, 0.5)])
    m = R.mean_ci(y, 0.0, 1.0)
    assert m["ci95"][0] <= m["mean"] <= m["ci95"][1] <= 1.0


def test_non_finite_values_are_left_out_and_an_empty_set_has_no_interval():
    m = R.mean_ci([0.5, np.nan, np.inf, 0.7])
    assert m["n"] == 2 and abs(m["mean"] - 0.6) < 1e-12
    assert R.mean_ci([np.nan]) == {"mean": None, "ci95": None, "n": 0}
