"""attacks/audit/power.py: the mechanism 'at twice the claim' is the Gaussian one tight there; the
step audit's simulated power (binomial evaluation counts) matches simulating every evaluation draw;
power rises with the sample and falls with the claim; a weak audit's verdict is inconclusive."""
from __future__ import annotations

import numpy as np
import pytest

from attacks.audit.bounds import choose_threshold, eps_lb_from_rates, verdict
from attacks.audit.power import gdp_mu_at, one_run_power, step_power
from defenses.accounting import gaussian_step_epsilon


@pytest.mark.parametrize("sigma", [0.6, 1.17, 3.0])
def test_the_gdp_mu_at_a_gaussian_mechanisms_tight_eps_is_one_over_its_sigma(sigma: float) -> None:
    eps = gaussian_step_epsilon(noise_multiplier=sigma, delta=1e-5)
    assert gdp_mu_at(eps, 1e-5) == pytest.approx(1.0 / sigma, rel=1e-6)


@pytest.mark.slow  # over 10 s: the fast tier stays under 5 minutes on 2 cores
def test_binomial_evaluation_counts_give_the_power_of_counting_every_draw() -> None:
    claim, delta, n = 1.0, 1e-5, 20_000
    fast = step_power(claim=claim, delta=delta, n_pilot=n, n_neg=n, n_pos=n, alpha=0.05, sims=200, seed=1)
    mu = gdp_mu_at(2 * claim, delta)
    rng, hits, sims = np.random.default_rng(2), 0, 100
    y = np.r_[np.zeros(n - n // 2, bool), np.ones(n // 2, bool)]
    for _ in range(sims):  # the slow way: draw and count every evaluation sample
        thr, _ = choose_threshold(rng.standard_normal(n) + mu * y, y, delta=delta, alpha=0.05)
        neg, pos = rng.standard_normal(n), rng.standard_normal(n) + mu
        fp, fn = int((neg >= thr).sum()), int((pos < thr).sum())
        hits += eps_lb_from_rates(fp=fp, n_neg=n, fn=fn, n_pos=n, delta=delta, alpha=0.05) > claim
    assert 0.1 < fast < 0.95  # a case in between, where the two could differ
    assert fast == pytest.approx(hits / sims, abs=0.15)  # two estimates of one power: sd 0.035 and 0.05


def test_power_rises_with_the_sample_and_falls_with_the_claim() -> None:
    kw = {"delta": 1e-5, "alpha": 0.05, "sims": 40, "seed": 0}
    small = step_power(claim=1.0, n_pilot=5000, n_neg=5000, n_pos=5000, **kw)
    large = step_power(claim=1.0, n_pilot=20_000, n_neg=100_000, n_pos=100_000, **kw)
    big_claim = step_power(claim=6.0, n_pilot=20_000, n_neg=100_000, n_pos=100_000, **kw)
    assert small < 0.2 and large >= 0.9 and big_claim < 0.5  # a rate audit is loose for Gaussians at eps 12


def test_the_one_run_audit_gains_power_with_canaries_and_without_it_says_inconclusive() -> None:
    """Against one Gaussian release per canary the one-run bound is weak: 100 canaries never refute a
    claim false by a factor of two, 20,000 sometimes do; either way far below 0.8."""
    weak = one_run_power(claim=1.0, delta=1e-5, m=100, beta=0.05, sims=20, seed=0)
    more = one_run_power(claim=0.2, delta=1e-5, m=20_000, beta=0.05, sims=5, seed=0)
    assert weak == 0.0 < more < 0.8
    assert verdict(0.3, 1.0, 4.4, power=weak) == "inconclusive"
    assert verdict(0.3, 1.0, 9.0, power=0.85) == "not refuted"
