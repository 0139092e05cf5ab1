"""The ConvXformer paper's privacy accounting read literally (Tariq et al., arXiv 2510.19352, section
"Privacy Analysis", Algorithm 1, Theorem 3 and Lemmas 4-5), beside the reconstruction the harness
audits GANI against (docs/defenses.md section 3.4).

The paper's text admits several readings, and they disagree by a factor of several:
- `printed`: the printed per-step RDP, R(lambda) = log(1 + q^2 lambda C(2 lambda, lambda)
  (e^{lambda / sigma^2} - 1)) / (lambda - 1), summed over the run's T steps, converted with
  eps = min over the printed order grid {1.1 + 0.1 i, i = 1..300} of T R(lambda) - log(delta) /
  (lambda - 1). C(2 lambda, lambda) of a non-integer order is Gamma(2 lambda + 1) / Gamma(lambda + 1)^2.
- `printed_epochs`: the same formula with T the epoch index, as Algorithm 1 calls the accountant,
  RDP(sigma, B / |D|, e, delta), after the last epoch.
- `lemma`: Lemma 4 with Lemma 5's amplification, eps(alpha) = T q^2 alpha sum_i w_i^2 / (2 sigma^2),
  converted as Theorem 3 does, eps = min_alpha eps(alpha) + log(1 / delta) / (alpha - 1), which is
  a + 2 sqrt(a log(1 / delta)) with a = T q^2 sum_i w_i^2 / (2 sigma^2). The weights are the data's;
  sum_i w_i^2 <= 1 with equality when one direction carries all the weight, its worst case, used here.
The harness's own reading (`Guarantee.epsilon`) is Opacus's subsampled-Gaussian RDP accountant at
the same sigma: the standard analysis the paper's formula resembles. None of the readings is proved
for GANI's mechanism (no per-example clipping, a data-dependent noise subspace): they are what the
paper claims, each way it can be read, so that an audit can be compared with every one of them.
"""
from __future__ import annotations

import math

PRINTED_ORDERS = tuple(1.1 + 0.1 * i for i in range(1, 301))


def _log_printed_rdp(order: float, sigma: float, q: float) -> float:
    """log of the printed R(lambda)'s argument minus 1, q^2 lambda C(2 lambda, lambda)(e^{lambda / sigma^2} - 1),
    in log space (it overflows a float for large orders)."""
    x = order / sigma**2
    log_expm1 = x + math.log1p(-math.exp(-x)) if x > 0 else -math.inf
    log_binom = math.lgamma(2 * order + 1) - 2 * math.lgamma(order + 1)
    return 2 * math.log(q) + math.log(order) + log_binom + log_expm1


def printed_epsilon(*, noise_multiplier: float, sample_rate: float, steps: int, delta: float) -> float:
    """The printed formula over `steps` compositions (see the module docstring)."""
    if noise_multiplier <= 0 or steps <= 0 or not 0 < sample_rate <= 1:
        return math.inf
    best = math.inf
    for order in PRINTED_ORDERS:
        z = _log_printed_rdp(order, noise_multiplier, sample_rate)
        per_step = (max(z, 0.0) + math.log1p(math.exp(-abs(z)))) / (order - 1)  # log(1 + e^z), stable
        best = min(best, steps * per_step - math.log(delta) / (order - 1))
    return best


def lemma_epsilon(*, noise_multiplier: float, sample_rate: float, steps: int, delta: float,
                  weight_sq: float = 1.0) -> float:
    """Lemmas 4-5 and Theorem 3 read literally, at sum_i w_i^2 = `weight_sq` (1: the worst case)."""
    if noise_multiplier <= 0 or steps <= 0:
        return math.inf
    a = steps * sample_rate**2 * weight_sq / (2 * noise_multiplier**2)
    return a + 2 * math.sqrt(a * math.log(1 / delta))


def paper_readings(*, noise_multiplier: float, sample_rate: float, steps: int, epochs: int,
                   delta: float) -> tuple[tuple[str, float], ...]:
    """Every literal reading of the paper's whole-run claim at this sigma and plan."""
    common = {"noise_multiplier": noise_multiplier, "sample_rate": sample_rate, "delta": delta}
    return (("printed", printed_epsilon(steps=steps, **common)),
            ("printed_epochs", printed_epsilon(steps=epochs, **common)),
            ("lemma", lemma_epsilon(steps=steps, **common)))


def paper_step_readings(*, noise_multiplier: float, delta: float) -> tuple[tuple[str, float], ...]:
    """The same readings of one step without subsampling (q = 1, T = 1), the step audit's game."""
    common = {"noise_multiplier": noise_multiplier, "sample_rate": 1.0, "steps": 1, "delta": delta}
    return (("printed", printed_epsilon(**common)), ("lemma", lemma_epsilon(**common)))
