from __future__ import annotations

import dataclasses
import json

import pytest

from core.config import Config, derived, require
from core.errors import ConfigError
from core.seeds import derive, np_rng, torch_gen


@dataclasses.dataclass(frozen=True, kw_only=True)
class Inner(Config):
    rate: float = 0.5
    names: tuple[str, ...] = ("a",)

    def validate(self) -> None:
        require(0 < self.rate <= 1, self, "rate", self.rate, "must be in (0, 1]")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Outer(Config):
    epochs: int = 3
    inner: Inner = dataclasses.field(default_factory=Inner)
    extra: dict = dataclasses.field(default_factory=dict)


def test_round_trip_through_json() -> None:
    cfg = Outer(epochs=5, inner=Inner(rate=0.25, names=("x", "y")), extra={"gani": {"rank": 4}})
    back = Outer.from_dict(json.loads(cfg.to_json()))
    assert back == cfg
    assert isinstance(back.inner.names, tuple)


def test_validation_names_field_and_value() -> None:
    with pytest.raises(ConfigError, match=r"Inner.rate=2.0.*\(0, 1\]"):
        Inner(rate=2.0)
    with pytest.raises(ConfigError, match="Inner.rate"):
        Outer.from_dict({"inner": {"rate": 0}})


def test_unknown_keys_are_refused() -> None:
    with pytest.raises(ConfigError, match="unknown key.*'epoch'"):
        Outer.from_dict({"epoch": 3})
    with pytest.raises(ConfigError, match="unknown key.*'rat'"):
        Outer.from_dict({"inner": {"rat": 0.1}})


def test_wrong_types_are_refused() -> None:
    with pytest.raises(ConfigError, match="Outer.epochs"):
        Outer.from_dict({"epochs": "three"})
    with pytest.raises(ConfigError, match="Outer.epochs"):
        Outer.from_dict({"epochs": True})


def test_frozen_and_keyword_only() -> None:
    cfg = Outer()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.epochs = 4  # type: ignore[misc]
    with pytest.raises(TypeError):
        Inner(0.5)  # type: ignore[misc]


def test_overrides() -> None:
    cfg = Outer().with_overrides(["epochs=7", "inner.rate=0.125", "inner.names=[\"p\",\"q\"]",
                                  "extra.gani={\"rank\": 2}"])
    assert cfg.epochs == 7 and cfg.inner.rate == 0.125 and cfg.inner.names == ("p", "q")
    assert cfg.extra == {"gani": {"rank": 2}}
    with pytest.raises(ConfigError, match="unknown key 'nope'"):
        Outer().with_overrides(["inner.nope=1"])
    with pytest.raises(ConfigError, match="key=value"):
        Outer().with_overrides(["epochs"])
    with pytest.raises(ConfigError, match="Inner.rate"):
        Outer().with_overrides(["inner.rate=5"])


@dataclasses.dataclass(frozen=True, kw_only=True)
class Paired(Config):
    """A rule across sections: inner.names needs at least `epochs` names."""

    epochs: int = 1
    inner: Inner = dataclasses.field(default_factory=Inner)

    def validate(self) -> None:
        require(len(self.inner.names) >= self.epochs, self, "epochs", self.epochs, "more than inner.names")


def test_overrides_apply_to_a_partial_dict_before_anything_validates() -> None:
    profile = {"epochs": 3, "inner": {"names": ["a", "b"]}}  # e.g. a flag's choice, invalid until --set fixes it
    with pytest.raises(ConfigError, match="Paired.epochs=3"):
        Paired.from_dict(profile).with_overrides(['inner.names=["a","b","c"]'])  # validated before the override
    data = Paired.overridden(profile, ['inner.names=["a","b","c"]'])
    assert Paired.from_dict(data) == Paired(epochs=3, inner=Inner(names=("a", "b", "c")))
    assert profile == {"epochs": 3, "inner": {"names": ["a", "b"]}}  # the caller's dict is left as it was
    # a section the partial dict lacks is created; its unknown keys are refused as in a whole one
    assert Paired.overridden({}, ["inner.rate=0.25"]) == {"inner": {"rate": 0.25}}
    with pytest.raises(ConfigError, match="unknown key 'nope'; known: \\['names', 'rate'\\]"):
        Paired.overridden({}, ["inner.nope=1"])
    with pytest.raises(ConfigError, match="'epochs' is not a config section"):
        Outer.overridden({"epochs": 1}, ["epochs.x=1"])


@dataclasses.dataclass(frozen=True, kw_only=True)
class Knob(Config):
    """A class that renamed a key: `clip` is now `max_grad_norm`."""

    RENAMED = {"clip": "max_grad_norm"}

    max_grad_norm: float = 1.0


@dataclasses.dataclass(frozen=True, kw_only=True)
class Holder(Config):
    knob: Knob = dataclasses.field(default_factory=Knob)
    label: str = "x"
    twice: str | None = derived()  # computed from `label`, never serialised

    def __post_init__(self) -> None:
        object.__setattr__(self, "twice", self.label * 2)
        super().__post_init__()


def test_a_renamed_key_is_refused_with_one_line_naming_the_new_one() -> None:
    with pytest.raises(ConfigError, match=r"^Knob.clip: renamed; use max_grad_norm$"):
        Knob.from_dict({"clip": 2.0})
    with pytest.raises(ConfigError, match=r"^Knob.clip: renamed; use max_grad_norm$"):
        Holder.from_dict({"knob": {"clip": 2.0}})
    with pytest.raises(ConfigError, match=r"^--set knob.clip: Knob.clip: renamed; use max_grad_norm$"):
        Holder.overridden({}, ["knob.clip=2"])
    assert Knob.from_dict({"max_grad_norm": 2.0}).max_grad_norm == 2.0


def test_saved_data_is_read_under_the_new_names() -> None:
    data, notes = Holder.renamed_keys({"knob": {"clip": 2.0}, "label": "y"})
    assert data == {"knob": {"max_grad_norm": 2.0}, "label": "y"} and notes == ["Knob.clip -> max_grad_norm"]
    assert Holder.from_dict(data).knob.max_grad_norm == 2.0
    both = {"knob": {"clip": 2.0, "max_grad_norm": 3.0}}  # both names: left for from_dict to refuse
    assert Holder.renamed_keys(both) == (both, [])


def test_a_derived_field_is_not_configuration() -> None:
    cfg = Holder(label="ab")
    assert cfg.twice == "abab" and "twice" not in cfg.to_dict()
    assert Holder.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="unknown key.*'twice'"):
        Holder.from_dict({"twice": "no"})
    assert dataclasses.replace(cfg, label="c").twice == "cc"  # replace passes it on; __post_init__ decides


def test_digest_changes_with_content() -> None:
    assert Outer().digest() == Outer().digest()
    assert Outer().digest() != Outer(epochs=4).digest()


def test_derived_seeds_are_stable_and_distinct() -> None:
    assert derive(0, "shadow", 1) == derive(0, "shadow", 1)
    seeds = {derive(0, "shadow", i) for i in range(100)} | {derive(1, "shadow", 0), derive(0, "target")}
    assert len(seeds) == 102
    assert np_rng(3, "x").integers(1 << 30) == np_rng(3, "x").integers(1 << 30)
    assert torch_gen(3, "x").initial_seed() == derive(3, "x")
