"""Defense plug-ins: the registry contract (every plug-in), DP-SGD's sensitivity and noise, AdaCliP's
post-processing property and its reduction to DP-SGD. Small synthetic parameter dicts only."""
from __future__ import annotations

import copy
import dataclasses
import json
import math
from pathlib import Path

import pytest
import torch
from torch import nn

import run_audit
from core.errors import ConfigError
from defenses import DEFENSES, TrainingPlan
from defenses.accounting import gaussian_step_epsilon, noise_multiplier
from defenses.adaclip import AdaClip, AdaClipConfig
from defenses.dpsgd import DpSgd, DpSgdConfig
from defenses.gaussian import ClippedGaussianDefense

PLAN = TrainingPlan(dataset_size=2000, batch_size=40, steps=200, eps=1.0, delta=1e-5)
SHAPES = {"conv.weight": (8, 3, 5), "conv.bias": (8,), "lin.weight": (4, 40), "lin.bias": (4,), "gain": ()}


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def make_grads(
    per_sample: bool, batch: int = 6, seed: int = 0, scale: float = 1.0
) -> dict[str, torch.Tensor]:
    g = gen(seed)
    lead = (batch,) if per_sample else ()
    return {k: scale * torch.randn(lead + s, generator=g) for k, s in SHAPES.items()}


def build(name: str, **cfg: object):
    cls = DEFENSES[name]
    return cls(cls.config_cls(**cfg), PLAN)


# -- the registry contract, for every plug-in ---------------------------------------------------
@pytest.mark.parametrize("name", sorted(DEFENSES))
def test_registry_key_is_the_name_and_file(name: str) -> None:
    cls = DEFENSES[name]
    assert cls.name == name
    assert cls.__module__ == "defenses." + name.replace("-", "_")  # a key's file: "-" written "_"
    assert cls.sampler in ("poisson", "shuffle")
    g = build(name).guarantee()
    assert g.kind in ("(eps,delta)-DP", "claimed (unproven)", "none")


@pytest.mark.parametrize("name", sorted(DEFENSES))
def test_release_is_deterministic_and_keeps_shapes(name: str) -> None:
    grads = make_grads(DEFENSES[name].per_sample)
    out1 = build(name).release(grads, generator=gen(7))
    out2 = build(name).release(grads, generator=gen(7))
    assert list(out1) == list(SHAPES)
    for k, s in SHAPES.items():
        assert out1[k].shape == torch.Size(s)
        assert torch.equal(out1[k], out2[k])
    out3 = build(name).release(grads, generator=gen(8))
    if name != "none":  # a different generator gives different noise
        assert any(not torch.equal(out1[k], out3[k]) for k in SHAPES)


@pytest.mark.parametrize("name", sorted(DEFENSES))
@pytest.mark.parametrize("case", ["zeros", "empty_batch", "huge"])
def test_release_never_nan(name: str, case: str) -> None:
    per_sample = DEFENSES[name].per_sample
    if case == "empty_batch" and not per_sample:
        pytest.skip("B = 0 only arises for per-sample defenses under Poisson sampling")
    batch = 0 if case == "empty_batch" else 5
    grads = make_grads(per_sample, batch=batch, scale=0.0 if case == "zeros" else 1e8)
    defense = build(name)
    for step in range(3):  # later steps use updated state (thresholds, estimates)
        out = defense.release(grads, generator=gen(step))
        for k, s in SHAPES.items():
            assert out[k].shape == torch.Size(s)
            assert torch.isfinite(out[k]).all(), (name, case, k)


@pytest.mark.parametrize("name", sorted(DEFENSES))
def test_per_sample_defenses_refuse_batchnorm(name: str) -> None:
    defense = build(name)
    bn_model = nn.Sequential(nn.Conv1d(6, 4, 3), nn.BatchNorm1d(4))
    ln_model = nn.Sequential(nn.Conv1d(6, 4, 3), nn.GroupNorm(1, 4))
    defense.check_model(ln_model)
    if DEFENSES[name].per_sample:
        with pytest.raises(ConfigError, match="BatchNorm"):
            defense.check_model(bn_model)
    else:
        defense.check_model(bn_model)


@pytest.mark.parametrize("name", sorted(DEFENSES))
def test_state_round_trip_replays_a_step(name: str) -> None:
    grads = make_grads(DEFENSES[name].per_sample)
    a = build(name)
    a.release(grads, generator=gen(1))
    b = build(name)
    b.load_state_dict(a.state_dict())
    ra, rb = a.release(grads, generator=gen(2)), b.release(grads, generator=gen(2))
    assert all(torch.equal(ra[k], rb[k]) for k in SHAPES)


@pytest.mark.parametrize("name", sorted(DEFENSES))
def test_unknown_config_key_fails(name: str) -> None:
    with pytest.raises(ConfigError, match="unknown key"):
        DEFENSES[name].config_cls.from_dict({"no_such_option": 1})


CLIPPING = sorted(n for n, cls in DEFENSES.items() if "max_grad_norm" in cls.config_cls().to_dict())


@pytest.mark.parametrize("name", CLIPPING)
def test_the_clipping_norm_has_one_name_in_every_defense(name: str) -> None:
    # C is `max_grad_norm` wherever a defense clips per-sample contributions; AdaCliP's old name is
    # refused with one line that names the new one
    assert {"dpsgd", "adaclip", "dpsgd-user", "gani-dp"} <= set(CLIPPING)
    defense = DEFENSES[name](DEFENSES[name].config_cls.from_dict({"max_grad_norm": 2.5}), PLAN)
    assert defense.clip_norm() == 2.5
    if name == "adaclip":
        with pytest.raises(ConfigError, match=r"^AdaClipConfig.clip_norm: renamed; use max_grad_norm$"):
            DEFENSES[name].config_cls.from_dict({"clip_norm": 2.5})


def test_the_old_adaclip_key_exits_2_naming_the_new_one(tmp_path: Path, capsys) -> None:
    profile = json.loads((Path(run_audit.__file__).parent / "configs" / "smoke.json").read_text())
    profile["defense_settings"] = {"adaclip": {"clip_norm": 2.0}}
    (tmp_path / "old.json").write_text(json.dumps(profile))
    for how in (["--set", "defense_settings.adaclip.clip_norm=2"], ["--profile", str(tmp_path / "old.json")]):
        out = tmp_path / "run"
        assert run_audit.main(["--profile", "smoke", "--defense", "adaclip", "--quiet", "--out", str(out), *how]) == 2
        assert capsys.readouterr().err == "error: AdaClipConfig.clip_norm: renamed; use max_grad_norm\n"
        assert not out.exists()


# -- DP-SGD ------------------------------------------------------------------------------------
def _slow_clip_ratios(before, grads: dict[str, torch.Tensor]) -> torch.Tensor:
    """Each row's norm in the space the defense clips in, over C, one row at a time in float64,
    from the defense's state before the release."""
    def row(i: int) -> dict[str, torch.Tensor]:
        if isinstance(before, AdaClip):  # clips (g - m) / b
            return {k: (g[i].double() - before.mean[k].double()) / before.scale[k].double() for k, g in grads.items()}
        assert isinstance(before, ClippedGaussianDefense), "a new row-clipping defense needs its reference here"
        return {k: g[i].double() for k, g in grads.items()}
    batch = next(iter(grads.values())).shape[0]
    return torch.tensor([math.sqrt(sum(float(t.pow(2).sum()) for t in row(i).values())) / before.clip_norm()
                         for i in range(batch)], dtype=torch.float64)


@pytest.mark.parametrize("name", sorted(DEFENSES))
def test_clip_ratios_are_each_rows_norm_over_its_bound(name: str) -> None:
    d = build(name)
    assert d.clip_ratios() is None  # nothing released yet
    per_sample = DEFENSES[name].per_sample
    for s in range(2):  # a running state (AdaCliP's estimates) away from its initial values
        d.release(make_grads(per_sample, batch=5, seed=40 + s), generator=gen(50 + s))
    grads = make_grads(per_sample, batch=6, seed=3)
    if per_sample:  # row norms from about 0.02 to 2000 against C = 1: some rows clipped, some not
        grads = {k: g * torch.logspace(-3, 2, 6).view(-1, *([1] * (g.dim() - 1))) for k, g in grads.items()}
    before = copy.deepcopy(d)
    d.release(grads, generator=gen(9))
    got = d.clip_ratios()
    if not per_sample:  # a mean-gradient defense has no rows to report
        assert got is None
        return
    torch.testing.assert_close(got.double(), _slow_clip_ratios(before, grads), rtol=1e-5, atol=1e-7)
    assert (got > 1).any() and (got < 1).any()


def test_dpsgd_one_example_moves_the_sum_by_at_most_c() -> None:
    clip = 0.7
    d = DpSgd(DpSgdConfig(max_grad_norm=clip), PLAN)
    g = gen(3)
    grads = {k: torch.randn((8, *s), generator=g) for k, s in SHAPES.items()}
    norms = torch.tensor([1e6, 1e3, 5.0, 1.0, 0.5, 1e-3, 0.0, 2e5])  # adversarial per-sample norms
    flat = torch.cat([v.reshape(8, -1) for v in grads.values()], 1)  # (B, d)
    scale = norms / flat.norm(dim=1)  # (B,)
    grads = {k: v * scale.view(-1, *[1] * (v.dim() - 1)) for k, v in grads.items()}  # (B,) -> (B, 1, ..)
    full = d.release(grads, generator=gen(11))
    for i in range(8):
        keep = [j for j in range(8) if j != i]
        without = d.release({k: v[keep] for k, v in grads.items()}, generator=gen(11))
        diff = torch.cat([(full[k] - without[k]).reshape(-1) for k in SHAPES]) * PLAN.batch_size  # (d,)
        moved = float(diff.norm())
        assert moved <= clip * (1 + 1e-4), (i, moved)
        expected = min(float(norms[i]), clip)
        assert moved == pytest.approx(expected, rel=1e-3, abs=1e-5)  # clipped, not dropped


def test_dpsgd_noise_std_is_sigma_c_over_b() -> None:
    plan = TrainingPlan(dataset_size=5000, batch_size=50, steps=100, eps=None, delta=1e-5)
    d = DpSgd(DpSgdConfig(max_grad_norm=0.7, noise_multiplier=1.3), plan)
    out = d.release({"w": torch.zeros(3, 100_000)}, generator=gen(5))["w"]
    assert float(out.mean()) == pytest.approx(0.0, abs=4 * 1.3 * 0.7 / 50 / math.sqrt(1e5))
    assert float(out.std()) == pytest.approx(1.3 * 0.7 / 50, rel=0.02)


def test_dpsgd_calibration_and_guarantee() -> None:
    d = DpSgd(DpSgdConfig(), PLAN)
    assert d.sigma == noise_multiplier(eps=1.0, delta=1e-5, sample_rate=PLAN.sample_rate, steps=PLAN.steps)
    g = d.guarantee()
    assert (g.kind, g.privacy_unit, g.accountant, g.sampler) == ("(eps,delta)-DP", "window", "rdp", "poisson")
    assert 0.95 <= g.epsilon <= 1.0 and g.delta == 1e-5
    assert d.per_step_claim() == gaussian_step_epsilon(noise_multiplier=d.sigma, delta=1e-5)
    assert d.sampler == "poisson"


def test_dpsgd_shuffle_sampler_is_not_reported_as_proven() -> None:
    d = DpSgd(DpSgdConfig(sampler="shuffle"), PLAN)
    g = d.guarantee()
    assert d.sampler == "shuffle" and g.sampler == "shuffle"
    assert g.kind == "claimed (unproven)" and "Poisson" in g.note


def test_dpsgd_needs_a_target_or_a_noise_multiplier() -> None:
    plan = TrainingPlan(dataset_size=100, batch_size=10, steps=10, eps=None, delta=1e-5)
    with pytest.raises(ConfigError, match="noise_multiplier"):
        DpSgd(DpSgdConfig(), plan)
    d = DpSgd(DpSgdConfig(noise_multiplier=2.0), plan)
    assert d.sigma == 2.0 and d.guarantee().epsilon > 0 and "set by config" in d.guarantee().note


@pytest.mark.parametrize("name", sorted(n for n, cls in DEFENSES.items()
                                  if "noise_multiplier" in {f.name for f in dataclasses.fields(cls.config_cls)}))
def test_without_noise_a_gaussian_defense_claims_nothing(name: str) -> None:
    """sigma = 0 (a diagnostic run: clipping without noise) gives eps = inf, which is no claim at all:
    kind "none" (so no audit verdict), no per-step claim; any sigma > 0 keeps its finite claim."""
    cls = DEFENSES[name]
    silent = cls(cls.config_cls.from_dict({"noise_multiplier": 0.0}), PLAN)
    g = silent.guarantee()
    assert g.kind == "none" and g.audited_epsilon is None and "no finite epsilon" in g.note
    assert silent.per_step_claim() is None
    noisy = cls(cls.config_cls.from_dict({"noise_multiplier": 0.5}), PLAN)
    assert noisy.guarantee().kind in ("(eps,delta)-DP", "claimed (unproven)")
    assert math.isfinite(noisy.guarantee().audited_epsilon) and "no finite epsilon" not in noisy.guarantee().note
    assert noisy.per_step_claim() == pytest.approx(gaussian_step_epsilon(noise_multiplier=0.5, delta=PLAN.delta))


@pytest.mark.parametrize(
    "kwargs,field",
    [({"max_grad_norm": 0.0}, "max_grad_norm"), ({"accountant": "gdp"}, "accountant"),
     ({"noise_multiplier": -1.0}, "noise_multiplier"), ({"sampler": "uniform"}, "sampler")],
)
def test_dpsgd_config_validation(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=f"DpSgdConfig.{field}"):
        DpSgdConfig(**kwargs)


# -- AdaCliP -----------------------------------------------------------------------------------
def test_adaclip_reduces_to_dpsgd_at_zero_mean_unit_scale() -> None:
    grads = make_grads(True, batch=7, scale=3.0)
    dp = DpSgd(DpSgdConfig(max_grad_norm=1.5, noise_multiplier=1.1), PLAN)
    ada = AdaClip(AdaClipConfig(max_grad_norm=1.5, noise_multiplier=1.1), PLAN)
    first = ada.release(grads, generator=gen(4))  # the initial state is m = 0, b = 1
    ref = dp.release(grads, generator=gen(4))
    for k in SHAPES:
        torch.testing.assert_close(first[k], ref[k], rtol=1e-5, atol=1e-6)
    # after the estimates moved, loading m = 0, b = 1 again gives DP-SGD again
    assert any(not torch.allclose(v, torch.ones_like(v)) for v in ada.state_dict()["scale"].values())
    state = ada.state_dict()
    ada.load_state_dict({
        "mean": {k: torch.zeros_like(v) for k, v in state["mean"].items()},
        "var": state["var"],
        "scale": {k: torch.ones_like(v) for k, v in state["scale"].items()},
    })
    again, ref2 = ada.release(grads, generator=gen(9)), dp.release(grads, generator=gen(9))
    for k in SHAPES:
        torch.testing.assert_close(again[k], ref2[k], rtol=1e-5, atol=1e-6)


def _adaclip_with_nontrivial_state() -> AdaClip:
    ada = AdaClip(AdaClipConfig(noise_multiplier=0.5), PLAN)
    for s in range(3):
        ada.release(make_grads(True, batch=5, seed=20 + s), generator=gen(30 + s))
    return ada


def test_adaclip_estimates_read_only_the_noised_release() -> None:
    ada = _adaclip_with_nontrivial_state()
    seen = []
    original = ada._update_estimates
    ada._update_estimates = lambda released: (seen.append(released), original(released))[1]
    out = ada.release(make_grads(True, seed=40), generator=gen(41))
    assert len(seen) == 1 and all(seen[0][k] is out[k] for k in SHAPES)


def test_adaclip_raw_gradients_with_the_same_release_give_the_same_estimates() -> None:
    base = _adaclip_with_nontrivial_state()
    m, b = base.mean, base.scale
    g = gen(50)
    directions = {k: torch.randn((4, *s), generator=g) for k, s in SHAPES.items()}
    norm = torch.cat([v.reshape(4, -1) for v in directions.values()], 1).norm(dim=1)  # (B,)
    unit = {k: v / norm.view(-1, *[1] * (v.dim() - 1)) for k, v in directions.items()}  # (B,) -> (B, 1, ..)
    # two raw gradient sets, 10x and 1000x outside the clipping ball in the transformed space,
    # so they clip to the same vectors and produce the same noised release
    set_a = {k: m[k] + b[k] * 10.0 * unit[k] for k in SHAPES}
    set_b = {k: m[k] + b[k] * 1000.0 * unit[k] for k in SHAPES}
    ada_a, ada_b = _adaclip_with_nontrivial_state(), _adaclip_with_nontrivial_state()
    rel_a, rel_b = ada_a.release(set_a, generator=gen(51)), ada_b.release(set_b, generator=gen(51))
    for k in SHAPES:
        torch.testing.assert_close(rel_a[k], rel_b[k], rtol=1e-5, atol=1e-6)
        for part in ("mean", "var", "scale"):
            torch.testing.assert_close(ada_a.state_dict()[part][k], ada_b.state_dict()[part][k])
    assert float((set_a["lin.weight"] - set_b["lin.weight"]).abs().max()) > 1.0  # raw sets differ


def test_adaclip_estimate_update_follows_the_paper() -> None:
    cfg = AdaClipConfig(noise_multiplier=0.8, beta1=0.5, beta2=0.7)
    ada = AdaClip(cfg, PLAN)
    out = ada.release(make_grads(True), generator=gen(60))
    d = sum(math.prod(s) for s in SHAPES.values())
    noise_sd = 0.8 * 1.0 / PLAN.batch_size
    var = {}
    for k in SHAPES:
        torch.testing.assert_close(ada.mean[k], 0.5 * out[k])  # m = beta1 * 0 + (1 - beta1) g~
        v = (out[k].pow(2) - noise_sd**2).clamp(cfg.h1, cfg.h2)  # m_old = 0, b_old = 1
        var[k] = 0.7 / d + 0.3 * v
        torch.testing.assert_close(ada.var[k], var[k])
    total = sum(float(v.sqrt().sum()) for v in var.values())
    for k in SHAPES:
        torch.testing.assert_close(ada.scale[k], (var[k].pow(0.25) * math.sqrt(total)).clamp(max=cfg.max_scale))
    assert ada.guarantee().kind == "(eps,delta)-DP"
    assert ada.per_step_claim() == gaussian_step_epsilon(noise_multiplier=0.8, delta=PLAN.delta)


@pytest.mark.parametrize("max_scale", [None, 1.0])
def test_adaclip_scale_cap_keeps_noise_dominated_estimates_from_diverging(max_scale: float | None) -> None:
    # d = 2e4 coordinates, B = 64, sigma = 1, tiny true gradients: every variance estimate is noise
    plan = TrainingPlan(dataset_size=10_000, batch_size=64, steps=1000, eps=None, delta=1e-5)
    ada = AdaClip(AdaClipConfig(noise_multiplier=1.0, max_scale=max_scale), plan)
    g = gen(70)
    for _ in range(300):
        out = ada.release({"w": 1e-3 * torch.randn(64, 200, 100, generator=g)}, generator=g)
    dpsgd_noise_sd = 1.0 * 1.0 / 64
    if max_scale is None:  # the paper's rule: b and the released noise grow geometrically
        assert float(ada.scale["w"].max()) > 5.0 and float(out["w"].std()) > 5 * dpsgd_noise_sd
    else:  # capped: never more noise per coordinate than DP-SGD with the same clip and sigma
        assert float(ada.scale["w"].max()) <= max_scale
        assert float(out["w"].std()) < 1.1 * dpsgd_noise_sd


def test_adaclip_rejects_bad_state_and_config() -> None:
    ada = AdaClip(AdaClipConfig(), PLAN)
    with pytest.raises(ConfigError, match="keys"):
        ada.load_state_dict({"mean": {}})
    with pytest.raises(ConfigError, match="scale"):
        ada.load_state_dict({"mean": {"w": torch.zeros(2)}, "var": {"w": torch.ones(2)},
                             "scale": {"w": torch.zeros(2)}})
    with pytest.raises(ConfigError, match="AdaClipConfig.h2"):
        AdaClipConfig(h1=1.0, h2=0.5)
    with pytest.raises(ConfigError, match="AdaClipConfig.max_scale"):
        AdaClipConfig(max_scale=0.0)
