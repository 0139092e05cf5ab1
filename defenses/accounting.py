"""Privacy accounting: noise calibration and epsilon on Opacus's accountants, and the per-step claim.

Sources:
- Subsampled-Gaussian accounting over `steps` compositions: Opacus 1.6 `opacus.accountants`
  ("rdp": Mironov 2017 / Mironov, Talwar, Zhang 2019 with the Balle et al. 2020 conversion;
  "prv": Gopi, Lee, Wutschitz 2021, upper estimate). Both assume Poisson subsampling with rate q
  and a Gaussian mechanism of noise multiplier sigma (std / sensitivity) at every step.
- Calibration: `opacus.accountants.utils.get_noise_multiplier` (doubling then bisection; returns
  the upper end of the bracket, so `epsilon(noise_multiplier(eps)) <= eps` by construction).
- Per-step claim: the analytic Gaussian mechanism, Balle & Wang 2018 (ICML), Theorem 8: a
  Gaussian mechanism with L2 sensitivity 1 and std sigma is (eps, delta)-DP iff
      Phi(1/(2 sigma) - eps sigma) - e^eps Phi(-1/(2 sigma) - eps sigma) <= delta,
  and the left side decreases in eps, so the tight eps is found by bisection.

Departures: Opacus's `ValueError`s (budget too low, PRV "cannot compute epsilon") are re-raised as
`ConfigError` naming the arguments; `noise_multiplier` results are memoised because every shadow
model builds its own defense with the same plan. A noise multiplier of 0 means no noise: epsilon is
infinite (Opacus would divide by zero).
"""
from __future__ import annotations

import functools
import logging
import math
import warnings

from scipy.stats import norm

from core.config import require
from core.errors import ConfigError

ACCOUNTANTS = ("rdp", "prv")


def require_accounting(cfg: object) -> None:
    """Validate a defense config's `accountant` and `noise_multiplier` fields (ConfigError names them)."""
    accountant, sigma = cfg.accountant, cfg.noise_multiplier
    require(accountant in ACCOUNTANTS, cfg, "accountant", accountant, f"one of {ACCOUNTANTS}")
    require(sigma is None or sigma >= 0, cfg, "noise_multiplier", sigma, "must be >= 0 (or null to calibrate)")
log = logging.getLogger(__name__)


def _check_common(*, delta: float, sample_rate: float, steps: int, accountant: str) -> None:
    if accountant not in ACCOUNTANTS:
        raise ConfigError(f"accountant={accountant!r}: unknown; known: {list(ACCOUNTANTS)}")
    if not 0.0 < delta < 1.0:
        raise ConfigError(f"delta={delta!r}: must be in (0, 1)")
    if not 0.0 < sample_rate <= 1.0:
        raise ConfigError(f"sample_rate={sample_rate!r}: must be in (0, 1]")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ConfigError(f"steps={steps!r}: must be an integer >= 1")


def _check_sigma(noise_multiplier: float) -> None:
    ok = isinstance(noise_multiplier, int | float) and not isinstance(noise_multiplier, bool)
    if not (ok and math.isfinite(noise_multiplier) and noise_multiplier >= 0):
        raise ConfigError(f"noise_multiplier={noise_multiplier!r}: must be a finite number >= 0")


def noise_multiplier(
    *, eps: float, delta: float, sample_rate: float, steps: int, accountant: str = "rdp"
) -> float:
    """Smallest noise multiplier (to Opacus's 0.01 tolerance in eps) reaching (eps, delta) over `steps`."""
    if not (isinstance(eps, int | float) and math.isfinite(eps) and eps > 0):
        raise ConfigError(f"eps={eps!r}: must be a finite number > 0")
    _check_common(delta=delta, sample_rate=sample_rate, steps=steps, accountant=accountant)
    return _noise_multiplier_cached(float(eps), float(delta), float(sample_rate), int(steps), accountant)


@functools.lru_cache(maxsize=256)
def _noise_multiplier_cached(eps: float, delta: float, q: float, steps: int, accountant: str) -> float:
    from opacus.accountants.utils import get_noise_multiplier

    try:
        with warnings.catch_warnings():
            # the bracketing probes (sigma = 20, 40, ...) hit the largest RDP order; not our answer
            warnings.simplefilter("ignore", UserWarning)
            return float(
                get_noise_multiplier(
                    target_epsilon=eps, target_delta=delta, sample_rate=q, steps=steps, accountant=accountant
                )
            )
    except (ValueError, RuntimeError, FloatingPointError) as exc:
        hint = " (try accountant='rdp')" if accountant == "prv" else ""
        raise ConfigError(
            f"cannot calibrate noise for eps={eps}, delta={delta}, sample_rate={q}, steps={steps} "
            f"with accountant {accountant!r}: {exc}{hint}"
        ) from exc


def epsilon(
    *, noise_multiplier: float, sample_rate: float, steps: int, delta: float, accountant: str = "rdp"
) -> float:
    """Epsilon at `delta` of `steps` Poisson-subsampled Gaussian steps with this noise multiplier."""
    _check_sigma(noise_multiplier)
    _check_common(delta=delta, sample_rate=sample_rate, steps=steps, accountant=accountant)
    if noise_multiplier == 0:
        return math.inf
    from opacus.accountants import create_accountant

    acc = create_accountant(mechanism=accountant)
    acc.history = [(float(noise_multiplier), float(sample_rate), int(steps))]
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", UserWarning)
            eps = float(acc.get_epsilon(delta=delta))
        for w in caught:  # e.g. "optimal order is the largest alpha": still a valid upper bound
            log.info("accountant %s: %s", accountant, w.message)
        return eps
    except (ValueError, RuntimeError, FloatingPointError) as exc:
        hint = " (try accountant='rdp')" if accountant == "prv" else ""
        raise ConfigError(
            f"cannot compute epsilon for noise_multiplier={noise_multiplier}, sample_rate={sample_rate}, "
            f"steps={steps}, delta={delta} with accountant {accountant!r}: {exc}{hint}"
        ) from exc


@functools.lru_cache(maxsize=256)
def pld_epsilon(*, noise_multiplier: float, sample_rate: float, steps: int, delta: float) -> float:
    """Epsilon at `delta` of the same Poisson-subsampled Gaussian composition under the privacy-loss-
    distribution accountant (Google's dp-accounting, `PLDAccountant`; Koskela, Jalko, Honkela 2020;
    Doroshenko et al. 2022), a tighter reading of the claim than RDP's conversion. Memoised: every
    model of a bank builds the same defense."""
    _check_sigma(noise_multiplier)
    _check_common(delta=delta, sample_rate=sample_rate, steps=steps, accountant="rdp")
    if noise_multiplier == 0:
        return math.inf
    from dp_accounting import dp_event, pld

    event = dp_event.PoissonSampledDpEvent(float(sample_rate), dp_event.GaussianDpEvent(float(noise_multiplier)))
    acc = pld.PLDAccountant()
    acc.compose(dp_event.SelfComposedDpEvent(event, int(steps)))
    return float(acc.get_epsilon(delta))


def _gaussian_delta(eps: float, sigma: float) -> float:
    """delta(eps) of the Gaussian mechanism with sensitivity 1 and std sigma (Balle & Wang, Thm 8)."""
    a = 1.0 / (2.0 * sigma)
    first = norm.cdf(a - eps * sigma)
    # e^eps * Phi(-a - eps sigma) in log space: the product under/overflows for large eps.
    second = math.exp(eps + norm.logcdf(-a - eps * sigma))
    return float(first - second)


def gaussian_step_epsilon(*, noise_multiplier: float, delta: float) -> float:
    """Tight epsilon at `delta` of one Gaussian mechanism with sensitivity 1 and std `noise_multiplier`."""
    _check_sigma(noise_multiplier)
    if not 0.0 < delta < 1.0:
        raise ConfigError(f"delta={delta!r}: must be in (0, 1)")
    sigma = float(noise_multiplier)
    if sigma == 0.0:
        return math.inf
    if _gaussian_delta(0.0, sigma) <= delta:
        return 0.0
    lo, hi = 0.0, 1.0
    while _gaussian_delta(hi, sigma) > delta:
        lo, hi = hi, 2.0 * hi
        if hi > 1e6:
            return math.inf
    for _ in range(200):  # bisection to float precision on a monotone function
        mid = 0.5 * (lo + hi)
        if _gaussian_delta(mid, sigma) > delta:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * max(1.0, hi):
            break
    return hi  # the upper end: a valid (never optimistic) claim


def calibrate(
    *, who: str, eps: float | None, delta: float, sample_rate: float, steps: int, accountant: str,
    override: float | None,
) -> tuple[float, float]:
    """(noise multiplier, accounted epsilon) for a defense: calibrated to `eps`, or `override` if set.

    who: the config class name, so that an error names the field to fix.
    """
    if override is not None:
        sigma = float(override)
    elif eps is None:
        raise ConfigError(f"{who}.noise_multiplier=None: the plan has no target eps; set one of them")
    else:
        sigma = noise_multiplier(
            eps=eps, delta=delta, sample_rate=sample_rate, steps=steps, accountant=accountant
        )
    eps_acc = epsilon(
        noise_multiplier=sigma, sample_rate=sample_rate, steps=steps, delta=delta, accountant=accountant
    )
    return sigma, eps_acc
