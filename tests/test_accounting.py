"""Accounting: calibration and epsilon agree with Opacus; the analytic Gaussian per-step epsilon is tight."""
from __future__ import annotations

import dataclasses
import math

import pytest
from opacus.accountants import PRVAccountant, RDPAccountant
from opacus.accountants.utils import get_noise_multiplier
from scipy.stats import norm

from core.errors import ConfigError
from defenses.accounting import epsilon, gaussian_step_epsilon, noise_multiplier

DELTA = 1e-5
# Opacus's own bracketing probes (called directly here) warn about the largest RDP order
pytestmark = pytest.mark.filterwarnings("ignore:Optimal order is the largest alpha")


@pytest.mark.parametrize("eps,q,steps", [(1.0, 0.01, 1000), (0.5, 0.05, 200), (4.0, 0.1, 300)])
def test_rdp_calibration_matches_opacus_and_meets_target(eps: float, q: float, steps: int) -> None:
    sigma = noise_multiplier(eps=eps, delta=DELTA, sample_rate=q, steps=steps)
    ref = get_noise_multiplier(
        target_epsilon=eps, target_delta=DELTA, sample_rate=q, steps=steps, accountant="rdp"
    )
    assert sigma == pytest.approx(ref)
    spent = epsilon(noise_multiplier=sigma, sample_rate=q, steps=steps, delta=DELTA)
    assert spent <= eps  # the calibrated sigma never overspends ...
    assert spent >= eps - 0.05  # ... and is not needlessly loose


def test_prv_calibration_matches_opacus_and_meets_target() -> None:
    eps, q, steps = 1.0, 0.02, 500
    sigma = noise_multiplier(eps=eps, delta=DELTA, sample_rate=q, steps=steps, accountant="prv")
    ref = get_noise_multiplier(
        target_epsilon=eps, target_delta=DELTA, sample_rate=q, steps=steps, accountant="prv"
    )
    assert sigma == pytest.approx(ref)
    assert epsilon(noise_multiplier=sigma, sample_rate=q, steps=steps, delta=DELTA, accountant="prv") <= eps
    # PRV is tighter than RDP: it needs less noise for the same target
    assert sigma < noise_multiplier(eps=eps, delta=DELTA, sample_rate=q, steps=steps)


@pytest.mark.parametrize(
    "sigma,q,steps", [(0.8, 0.01, 500), (1.5, 0.1, 100), (3.0, 1.0, 10), (1.0, 0.004, 2000)]
)
def test_epsilon_equals_a_step_by_step_opacus_accountant(sigma: float, q: float, steps: int) -> None:
    acc = RDPAccountant()
    for _ in range(steps):
        acc.step(noise_multiplier=sigma, sample_rate=q)
    assert epsilon(noise_multiplier=sigma, sample_rate=q, steps=steps, delta=DELTA) == pytest.approx(
        acc.get_epsilon(delta=DELTA), rel=1e-9
    )


def test_prv_epsilon_equals_a_step_by_step_opacus_accountant() -> None:
    acc = PRVAccountant()
    for _ in range(300):
        acc.step(noise_multiplier=1.1, sample_rate=0.02)
    ours = epsilon(noise_multiplier=1.1, sample_rate=0.02, steps=300, delta=DELTA, accountant="prv")
    assert ours == pytest.approx(acc.get_epsilon(delta=DELTA), rel=1e-6)


def test_epsilon_decreases_with_noise_and_grows_with_steps() -> None:
    e = [epsilon(noise_multiplier=s, sample_rate=0.01, steps=1000, delta=DELTA) for s in (0.7, 1.0, 2.0)]
    assert e[0] > e[1] > e[2]
    assert epsilon(noise_multiplier=1.0, sample_rate=0.01, steps=2000, delta=DELTA) > e[1]
    assert epsilon(noise_multiplier=0.0, sample_rate=0.01, steps=10, delta=DELTA) == math.inf


def _gdp_delta(eps: float, sigma: float) -> float:
    """delta(eps) of mu-GDP with mu = 1/sigma (Dong, Roth, Su 2019, Cor. 2.13): an independent form."""
    mu = 1.0 / sigma
    return norm.cdf(-eps / mu + mu / 2) - math.exp(eps) * norm.cdf(-eps / mu - mu / 2)


@pytest.mark.parametrize("sigma", [0.3, 0.7, 1.0, 2.0, 5.0])
def test_gaussian_step_epsilon_is_tight(sigma: float) -> None:
    eps = gaussian_step_epsilon(noise_multiplier=sigma, delta=DELTA)
    assert _gdp_delta(eps, sigma) <= DELTA * (1 + 1e-6)  # valid
    assert _gdp_delta(eps * 0.999, sigma) > DELTA  # tight: a bit less would not be


def test_gaussian_step_epsilon_known_values_and_edges() -> None:
    # the classical bound sigma = sqrt(2 ln(1.25/delta)) / eps (eps < 1) is looser than the analytic one
    eps_classic = 0.5
    sigma = math.sqrt(2 * math.log(1.25 / DELTA)) / eps_classic
    assert gaussian_step_epsilon(noise_multiplier=sigma, delta=DELTA) < eps_classic
    assert gaussian_step_epsilon(noise_multiplier=1.0, delta=DELTA) == pytest.approx(4.3772, abs=1e-3)
    assert gaussian_step_epsilon(noise_multiplier=0.0, delta=DELTA) == math.inf
    assert gaussian_step_epsilon(noise_multiplier=1e6, delta=DELTA) == 0.0  # delta(0) <= delta already
    big = [gaussian_step_epsilon(noise_multiplier=s, delta=DELTA) for s in (0.5, 1.0, 2.0)]
    assert big[0] > big[1] > big[2]


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"eps": 0.0}, "eps"),
        ({"eps": -1.0}, "eps"),
        ({"delta": 0.0}, "delta"),
        ({"delta": 1.0}, "delta"),
        ({"sample_rate": 0.0}, "sample_rate"),
        ({"sample_rate": 1.5}, "sample_rate"),
        ({"steps": 0}, "steps"),
        ({"accountant": "gdp"}, "accountant"),
    ],
)
def test_bad_arguments_raise_config_error_naming_them(kwargs: dict, field: str) -> None:
    args = {"eps": 1.0, "delta": DELTA, "sample_rate": 0.01, "steps": 100, "accountant": "rdp"} | kwargs
    with pytest.raises(ConfigError, match=field):
        noise_multiplier(**args)
    if field != "eps":
        e_args = {k: v for k, v in args.items() if k != "eps"}
        with pytest.raises(ConfigError, match=field):
            epsilon(noise_multiplier=1.0, **e_args)


def test_bad_noise_multiplier_and_unreachable_budget() -> None:
    with pytest.raises(ConfigError, match="noise_multiplier"):
        epsilon(noise_multiplier=-1.0, sample_rate=0.1, steps=10, delta=DELTA)
    with pytest.raises(ConfigError, match="noise_multiplier"):
        gaussian_step_epsilon(noise_multiplier=float("nan"), delta=DELTA)
    with pytest.raises(ConfigError, match="delta"):
        gaussian_step_epsilon(noise_multiplier=1.0, delta=0.0)
    with pytest.raises(ConfigError, match="cannot calibrate"):
        noise_multiplier(eps=1e-9, delta=DELTA, sample_rate=1.0, steps=10_000)


@pytest.mark.parametrize(("sigma", "q", "steps"), [(1.0, 0.013, 1232), (0.8, 0.05, 200), (2.0, 0.01, 3000)])
def test_the_pld_reading_agrees_with_opacus_prv_and_is_below_rdp(sigma: float, q: float, steps: int) -> None:
    """Two implementations of (near-)exact accounting, Google's PLD and Opacus's PRV, agree; both sit
    below the RDP conversion of the same composition."""
    from defenses.accounting import pld_epsilon
    pld = pld_epsilon(noise_multiplier=sigma, sample_rate=q, steps=steps, delta=DELTA)
    prv = epsilon(noise_multiplier=sigma, sample_rate=q, steps=steps, delta=DELTA, accountant="prv")
    rdp = epsilon(noise_multiplier=sigma, sample_rate=q, steps=steps, delta=DELTA, accountant="rdp")
    assert pld == pytest.approx(prv, rel=0.05) and pld < rdp


def test_the_audited_claim_is_the_tighter_reading() -> None:
    from defenses.base import Guarantee
    g = Guarantee(kind="(eps,delta)-DP", epsilon=1.0, delta=1e-5, privacy_unit="window", accountant="rdp",
                  sampler="poisson", epsilon_pld=0.84)
    assert g.audited_epsilon == 0.84
    assert dataclasses.replace(g, epsilon_pld=None).audited_epsilon == 1.0
    assert dataclasses.replace(g, kind="none").audited_epsilon is None
