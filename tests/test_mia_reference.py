"""MIA fast-versus-slow checks: the reference balancing, LiRA (every mode and variance, the residual
statistic) and RMIA (its tuned `a` included) against slow, obviously correct loop implementations
on synthetic signals (tests/mia_signals.py)."""
from __future__ import annotations

import numpy as np
import pytest
from mia_signals import synth
from scipy import stats

from attacks.mia.base import Signals, balance, balance_rng
from attacks.mia.gauss import masked_median
from attacks.mia.lira import Lira, LiraConfig
from attacks.mia.rmia import Rmia, RmiaConfig
from attacks.stats import auc


# -- fast versus slow reference implementations --------------------------------------------------
def test_masked_median_matches_loop() -> None:
    rng = np.random.default_rng(3)
    x, mask = rng.normal(size=(7, 300)), rng.random((7, 300)) < 0.5
    want = [np.median(x[mask[:, j], j]) if mask[:, j].any() else np.nan for j in range(300)]
    np.testing.assert_allclose(masked_median(x, mask), want, equal_nan=True)


def slow_balance(keep: np.ndarray, priority: np.ndarray) -> np.ndarray:
    """Per example: the min(n_in, n_out) IN and OUT models of lowest priority (none if a side is empty)."""
    valid = np.zeros_like(keep)
    for j in range(keep.shape[1]):
        ins, outs = np.flatnonzero(keep[:, j]), np.flatnonzero(~keep[:, j])
        n = min(len(ins), len(outs))
        for side in (ins, outs):
            valid[side[np.argsort(priority[side, j], kind="stable")[:n]], j] = True
    return valid


@pytest.mark.parametrize("grouped", [False, True])
def test_balance_matches_loop(grouped: bool) -> None:
    keep = np.repeat(np.random.default_rng(11).random((9, 100)) < 0.4, 4, axis=1)  # (K, R) -> (K, 4 R)
    keep[:, :4], keep[:, 4:8] = True, False  # one side empty: no reference survives
    groups = np.arange(400) // 4 if grouped else None
    sig = Signals(loss=np.ones(keep.shape), keep=keep, groups=groups)
    got = balance(sig, np.random.default_rng(3))
    rng = np.random.default_rng(3)
    priority = rng.random((9, 100))[:, groups] if grouped else rng.random((9, 400))
    want = slow_balance(keep, priority)
    np.testing.assert_array_equal(got.valid, want)
    np.testing.assert_array_equal(got.keep, keep & want)
    assert np.isnan(got.loss[~want]).all() and (got.loss[want] == 1).all()
    assert not got.valid[:, :8].any()
    if grouped:  # a recording's windows keep the same references
        assert (got.valid.reshape(9, 100, 4) == got.valid[:, ::4, None]).all()


def balanced_refs(sig: Signals, target: int) -> Signals:
    """The references an attack sees for `target` (the interface's balancing, tested above)."""
    return balance(sig.without(target), balance_rng(0, sig.n_models, target))


def slow_lira(sig: Signals, target: int, cfg: LiraConfig) -> np.ndarray:
    refs = balanced_refs(sig, target)
    loss = refs.loss
    use_in, use_out = refs.sides()
    c = cfg.c * np.median(loss[use_out])
    phi, phi_t = -np.log(loss + c), -np.log(sig.loss[target] + c)

    def side(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        vals = [phi[mask[:, j], j] for j in range(sig.n_examples)]
        n = np.array([len(v) for v in vals])
        mu = np.array([np.median(v) if len(v) else np.nan for v in vals])
        ss = np.array([((v - v.mean()) ** 2).sum() if len(v) else 0.0 for v in vals])
        pooled = ss[n > 0].sum() / (n[n > 0].sum() - (n > 0).sum())
        var = []
        for j in range(sig.n_examples):
            if cfg.variance == "per_example" and n[j] >= 2:
                var.append(ss[j] / (n[j] - 1))
            elif cfg.variance == "shrunk" and n[j] >= 1:
                var.append((cfg.prior_strength * pooled + ss[j]) / (cfg.prior_strength + n[j] - 1))
            else:
                var.append(pooled)
        return mu, np.array(var), n

    mu_out, var_out, n_out = side(use_out)
    if cfg.mode == "offline":
        for j in np.flatnonzero(n_out == 0):
            mu_out[j], var_out[j] = np.median(phi[use_out]), np.var(phi[use_out])
        return stats.norm.logcdf(phi_t, mu_out, np.sqrt(var_out))
    mu_in, var_in, n_in = side(use_in)
    shift = np.median([mu_in[j] - mu_out[j] for j in range(sig.n_examples) if n_in[j] and n_out[j]])
    med_out = np.median([mu_out[j] for j in range(sig.n_examples) if n_out[j]])
    for j in range(sig.n_examples):
        if not n_in[j] and not n_out[j]:  # no reference at all: the typical OUT location
            mu_out[j] = med_out
        mu_in[j] = mu_in[j] if n_in[j] else mu_out[j] + shift
        mu_out[j] = mu_out[j] if n_out[j] else mu_in[j] - shift
    norm = stats.norm
    return norm.logpdf(phi_t, mu_in, np.sqrt(var_in)) - norm.logpdf(phi_t, mu_out, np.sqrt(var_out))


@pytest.mark.parametrize("mode", ["online", "offline"])
@pytest.mark.parametrize("variance", ["global", "per_example", "shrunk"])
def test_lira_matches_slow_reference(mode: str, variance: str) -> None:
    sig = synth(m=6, n=300, seed=4)  # 5 references: some examples have no IN or no OUT model
    assert (sig.keep[1:].sum(0) == 0).any() and (sig.keep[1:].sum(0) == 5).any()  # the fallback runs
    cfg = LiraConfig(mode=mode, variance=variance)
    np.testing.assert_allclose(Lira(cfg).score(sig, 0, seed=0), slow_lira(sig, 0, cfg), rtol=1e-9, atol=1e-9)


def test_lira_residual_matches_slow_reference() -> None:
    sig = synth(m=8, n=200, seed=5)
    refs = balanced_refs(sig, 0)
    r = refs.resid
    want = np.zeros(sig.n_examples)
    params = []
    for mask in refs.sides():
        seen = [j for j in range(sig.n_examples) if mask[:, j].any()]
        mu = np.full((sig.n_examples, 2), np.nan)
        for j in seen:
            mu[j] = np.median(r[mask[:, j], j], axis=0)
        dev = [r[mask[:, j], j] - r[mask[:, j], j].mean(0) for j in seen]
        cov = sum(d.T @ d for d in dev) / (mask.sum() - len(seen))
        params.append((mu, cov))
    (mi, ci), (mo, co) = params
    both = ~np.isnan(mi[:, 0]) & ~np.isnan(mo[:, 0])
    assert not both.all()  # the fallback for examples without an IN (or OUT) model is exercised
    shift = np.median(mi[both] - mo[both], axis=0)
    none = np.isnan(mi[:, 0]) & np.isnan(mo[:, 0])  # no reference at all: the typical OUT location
    mo[none] = np.median(mo[~np.isnan(mo[:, 0])], axis=0)
    mi = np.where(np.isnan(mi), mo + shift, mi)
    mo = np.where(np.isnan(mo), mi - shift, mo)
    mvn = stats.multivariate_normal
    for j in range(sig.n_examples):
        x = sig.resid[0, j]
        want[j] = mvn.logpdf(x, mi[j], ci) - mvn.logpdf(x, mo[j], co)
    got = Lira(LiraConfig(statistic="residual")).score(sig, 0, seed=0)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-8)


def slow_rmia(sig: Signals, target: int, cfg: RmiaConfig, a: float) -> np.ndarray:
    refs = balanced_refs(sig, target)
    use_in, use_out = refs.sides()
    tau2 = np.median(refs.loss[use_out]) if cfg.tau2 is None else cfg.tau2
    p, p_t = np.exp(-refs.loss / (2 * tau2)), np.exp(-sig.loss[target] / (2 * tau2))

    def pr(p_ref: np.ndarray, p_out: np.ndarray) -> float:
        if cfg.mode == "online":
            return p_ref.mean()
        return 0.5 * ((1 + a) * (p_out.mean() if len(p_out) else p_ref.mean()) + (1 - a))

    typical = np.median([np.log(p[use_in[:, j] | use_out[:, j], j].mean()) for j in range(sig.n_examples)
                         if (use_in[:, j] | use_out[:, j]).any()])
    ratio = np.zeros(sig.n_examples)
    for j in range(sig.n_examples):
        used = p[use_in[:, j] | use_out[:, j], j]
        used = used if len(used) else np.array([np.exp(typical)])  # no reference: the typical mean
        ratio[j] = p_t[j] / pr(used, p[use_out[:, j], j])
    if sig.pop_loss is None or cfg.mode == "online":  # held-out z is an offline-mode option
        z_ratio = ratio
    else:  # z's Pr from as many references as an example's OUT fit uses (the typical count)
        n_out = use_out.sum(axis=0)
        h = int(np.median(n_out[n_out > 0]))
        pz = np.exp(-sig.pop_loss / (2 * tau2))
        z_ratio = np.array([pz[target, z] / pr(np.delete(pz[:, z], target)[:h], np.delete(pz[:, z], target)[:h])
                            for z in range(pz.shape[1])])
    return np.array([np.mean(ratio[x] / z_ratio > cfg.gamma) for x in range(sig.n_examples)])


@pytest.mark.parametrize(
    "cfg",
    [
        RmiaConfig(tune_a=False, a=0.3),
        RmiaConfig(tune_a=False, a=1.0, gamma=2.0),
        RmiaConfig(mode="online", gamma=1.5, tau2=0.5),
    ],
)
@pytest.mark.parametrize("with_population", [False, True])
def test_rmia_matches_slow_reference(cfg: RmiaConfig, with_population: bool) -> None:
    sig = synth(m=5, n=250, seed=6)
    if with_population:
        pop = np.exp(np.random.default_rng(1).normal(size=(5, 90)))
        sig = Signals(loss=sig.loss, keep=sig.keep, pop_loss=pop)
    got, want = Rmia(cfg).score(sig, 0, seed=0), slow_rmia(sig, 0, cfg, cfg.a)
    z = 250 if not with_population else 90
    assert np.max(np.abs(got - want)) <= 1.0 / z + 1e-12 and np.mean(np.abs(got - want)) < 1e-3


def test_rmia_tuned_a_is_the_grid_argmax_on_a_reference_model() -> None:
    sig = synth(m=8, n=1500, seed=7, delta=0.4)
    refs = balanced_refs(sig, 0)  # the target's row is not available to the tuning
    cfg = RmiaConfig(a_grid=(0.0, 0.25, 0.5, 0.75, 1.0))
    cols = refs.valid[0]  # the first reference model plays target where it is usable
    plain = Signals(loss=np.where(refs.valid, refs.loss, 0.0), keep=refs.keep, valid=refs.valid)
    aucs = [auc(Rmia(RmiaConfig(tune_a=False, a=a)).score(plain, 0, seed=0)[cols], refs.keep[0][cols])
            for a in cfg.a_grid]
    # scoring `plain` balances with this stream, which tune_a then uses while model 0 of refs plays target
    assert Rmia(cfg).tune_a(refs, balance_rng(0, refs.n_models, 0)) == cfg.a_grid[int(np.argmax(aucs))]
    assert max(aucs) - min(aucs) > 1e-4  # the grid matters on this data, so the test can fail


def test_rmia_with_too_few_references_to_tune_keeps_the_configured_a() -> None:
    """Two references: the one not playing target is IN or OUT for each example, never both, so
    balancing keeps none of it and no fold can be scored; the documented fallback is `a`, not the
    grid's first entry (an argmax over NaN AUCs)."""
    sig = synth(m=3, n=300, seed=8, delta=0.4)
    refs = balanced_refs(sig, 0)
    assert refs.n_models == 2
    for a in (0.3, 0.7):
        cfg = RmiaConfig(a=a, a_grid=(0.0, 0.5, 1.0))
        assert Rmia(cfg).tune_a(refs, balance_rng(0, refs.n_models, 0)) == a
