"""One run's configuration, its profiles, and the one config-identity function (docs/architecture.md
section 3).

`AuditConfig` is the whole run (profile, data, model, training, bank, the attack families' configs,
defense settings); `load_profile` reads a profile of configs/ (or a JSON file). `job_key` is the
identity of one table row's job: everything that determines its numbers and nothing else (not the
other rows' defenses, eps or seeds, not the profile's name). The finished-job cache is keyed by it,
and the gate's baseline digest and the default run-folder name are built from the same keys.

The run's defenses are resolved once, when the config is built: `RunConfig.catalog` (derived from
`run.plugins`, read by `defenses.load_plugins`) knows every defense name, and `AuditConfig.
defense_spec(name)` is the `DefenseSpec` the jobs and their workers carry. `migrate_saved` reads the
config.json of a run folder that an older version wrote (`--report-only`).
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from attacks.audit.run import AuditRunConfig
from attacks.bank import BankConfig
from attacks.gia.run import GiaRunConfig
from attacks.mia.run import MiaRunConfig
from attacks.tra.game import TraConfig
from core.backends import BackendConfig
from core.cache import content_key
from core.config import Config, derived, require
from core.device import device_kind, valid_spec
from core.errors import ConfigError
from defenses import DEFENSES, Catalog, DefenseSpec, load_plugins
from pipeline.tune import TuneConfig, search_space
from targets.data.sources import DataConfig
from targets.data.splits import SplitConfig
from targets.model import ModelConfig
from targets.train import TrainConfig

PROFILES = Path(__file__).resolve().parents[1] / "configs"
# the attack families, in the order their rows are written (pipeline/families.py runs them)
ATTACK_FAMILIES = ("mia", "gia", "tra", "audit")


@dataclasses.dataclass(frozen=True, kw_only=True)
class RunConfig(Config):
    """What to run: defenses x eps, the run seed, the guarantee's delta."""

    defenses: tuple[str, ...] = ("none",)
    eps: tuple[float, ...] = (1.0,)
    delta: float = 1e-5
    seed: int = 0
    seeds: int = 1  # repetitions with run seeds seed, seed+1, ...; the data stay those of `seed`
    max_val_windows: int = 4000
    attacks: tuple[str, ...] = ATTACK_FAMILIES
    plugins: tuple[str, ...] = ()  # files whose DEFENSES dicts add defenses (docs/plugins.md)
    device: str = "cpu"  # cpu, cuda[:N]; the CLI resolves auto before the config is written (core/device.py)
    # the built-in defenses and those of `plugins`, read once (kept by dataclasses.replace)
    catalog: Catalog = derived()

    def __post_init__(self) -> None:
        if not isinstance(self.plugins, tuple) or not all(isinstance(x, str) for x in self.plugins):
            raise ConfigError(f"RunConfig.plugins={self.plugins!r}: expected a list of file paths")
        if self.catalog is None or self.catalog.requested != self.plugins:
            object.__setattr__(self, "catalog", load_plugins(self.plugins))  # frozen: set once, here
        super().__post_init__()

    def validate(self) -> None:
        require(len(self.defenses) > 0, self, "defenses", self.defenses, "name at least one defense")
        for d in self.defenses:
            require(d in self.catalog, self, "defenses", d,
                    f"unknown defense; choose from {sorted(self.catalog.names)} or 'all'")
        require(len(self.eps) > 0, self, "eps", self.eps, "give at least one epsilon")
        for e in self.eps:
            require(e > 0 and np.isfinite(e), self, "eps", e, "epsilon must be a finite number > 0")
        require(0 < self.delta < 1, self, "delta", self.delta, "must be in (0, 1)")
        for a in self.attacks:
            require(a in ATTACK_FAMILIES, self, "attacks", a, f"unknown attack family; choose from {ATTACK_FAMILIES}")
        require(self.seed >= 0, self, "seed", self.seed, "must be >= 0")
        require(self.seeds >= 1, self, "seeds", self.seeds, "must be >= 1")
        require(self.max_val_windows >= 1, self, "max_val_windows", self.max_val_windows, "must be >= 1")
        for name in ("defenses", "eps", "attacks", "plugins"):  # a repeat would run (or load) one job twice
            values = getattr(self, name)
            repeated = sorted({v for v in values if values.count(v) > 1})
            require(not repeated, self, name, values, f"repeats {', '.join(map(str, repeated))}; give each once")
        require(valid_spec(self.device), self, "device", self.device, "expected auto, cpu, cuda or cuda:N")

    @property
    def seed_list(self) -> list[int]:
        return list(range(self.seed, self.seed + self.seeds))


@dataclasses.dataclass(frozen=True, kw_only=True)
class AuditConfig(Config):
    """One run's whole configuration; `defense_settings` maps a defense name to its config dict."""

    profile: str = "default"
    run: RunConfig = dataclasses.field(default_factory=RunConfig)
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    split: SplitConfig = dataclasses.field(default_factory=SplitConfig)
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    bank: BankConfig = dataclasses.field(default_factory=BankConfig)
    mia: MiaRunConfig = dataclasses.field(default_factory=MiaRunConfig)
    gia: GiaRunConfig = dataclasses.field(default_factory=GiaRunConfig)
    tra: TraConfig = dataclasses.field(default_factory=TraConfig)
    audit: AuditRunConfig = dataclasses.field(default_factory=AuditRunConfig)
    compute: BackendConfig = dataclasses.field(default_factory=BackendConfig)  # where jobs run, not what they compute
    tune: TuneConfig = dataclasses.field(default_factory=TuneConfig)  # public-data tuning (pipeline/tune.py)
    defense_settings: dict = dataclasses.field(default_factory=dict)

    def validate(self) -> None:
        catalog = self.run.catalog
        for name, settings in self.defense_settings.items():
            require(name in catalog, self, "defense_settings", name, f"unknown defense; known {sorted(catalog.names)}")
            catalog.spec(name, settings)  # raises ConfigError naming the bad key
        for name in self.tune.space:
            require(name in catalog, self.tune, "space", name, f"unknown defense; known {sorted(catalog.names)}")
        if self.tune.mode != "off":  # a bad range is refused before anything trains
            for name in self.run.defenses:
                search_space(catalog.defense_cls(name), name, self.tune, self.train)
        if "mia" in self.run.attacks:  # refused now rather than after the bank has trained
            for name, need in self.mia.models_needed().items():
                require(self.bank.n_models >= need, self.bank, "n_models", self.bank.n_models,
                        f"MIA attack {name!r} needs a bank of at least {need} models (the target and {need - 1} "
                        "shadows); raise --shadows, or leave it out of mia.attacks")

    def defense_spec(self, name: str) -> DefenseSpec:
        """Defense `name` of this run as the value the jobs and their workers carry."""
        return self.run.catalog.spec(name, self.defense_settings.get(name, {}))

    def defense_config(self, name: str) -> Config:
        return self.defense_spec(name).config()


Job = tuple[str, float | None]  # (defense, eps); eps None for a defense that takes none


def jobs(cfg: AuditConfig) -> list[Job]:
    """(defense, eps) pairs; the non-private baseline has no epsilon and runs once."""
    out: list[Job] = []
    for name in cfg.run.defenses:
        if cfg.run.catalog.defense_cls(name).takes_eps:
            out += [(name, e) for e in cfg.run.eps]
        else:
            out.append((name, None))
    return out


# config keys added after caches were keyed, with the value that computes what every earlier key did:
# at that value a key stays out of `job_key`, so older caches and kept folders stay valid
ADDED_LATER: dict[tuple[str, str], object] = {("tune", "repeats"): 1}


def job_key(cfg: AuditConfig, name: str, eps: float | None, seed: int) -> str:
    """The identity of one row's job: everything that determines its numbers, and nothing else."""
    d = cfg.to_dict()
    d.pop("profile")
    d.pop("compute")  # the backend changes where a job runs, never its numbers
    d["run"] = {k: v for k, v in d["run"].items() if k not in ("defenses", "eps", "seeds", "seed", "plugins")}
    d["run"]["device"] = device_kind(cfg.run.device)  # cuda:0 and cuda:1 compute alike
    d["run"]["plugin_files"] = sorted(f.digest for f in cfg.run.catalog.files)  # their content, not their paths
    d["defense_settings"] = cfg.defense_spec(name).key()
    for (section, key), neutral in ADDED_LATER.items():
        if d.get(section, {}).get(key) == neutral:
            del d[section][key]
    return content_key([d, name, eps, seed])


def gate_digest(cfg: AuditConfig) -> str:
    """The config a baseline stands for: the job keys of the first seed (a 3-seed baseline gates
    single-seed runs of the same rows)."""
    return content_key(sorted(job_key(cfg, n, e, cfg.run.seed) for n, e in jobs(cfg)))


def run_digest(cfg: AuditConfig) -> str:
    """The default run folder's name part: the profile and every job key of every seed."""
    keys = sorted(job_key(cfg, n, e, s) for n, e in jobs(cfg) for s in cfg.run.seed_list)
    return content_key([cfg.profile, keys])[:12]


def from_dict(data: dict[str, Any]) -> AuditConfig:
    """An AuditConfig from its JSON form; the plug-ins it names are read as it is built (RunConfig.catalog)."""
    return AuditConfig.from_dict(data)


# The name-keyed GIA choices of config.json files written before the choice followed capabilities:
# which of the built-in names of that time released a low-rank gradient.
_OLD_LOW_RANK = ("gani", "directional", "gani-dp")
_OLD_ANY = "*"


def _per_kind(old: dict[str, Any], what: str, fallback: Any) -> dict[str, Any]:
    """A name-keyed choice ({defense or "*": value}; a name without an entry took "*", or `fallback`)
    as one per kind of release; ConfigError when defenses of one kind had different values (no
    per-kind config says that)."""
    def value(name: str) -> Any:
        return old.get(name, old.get(_OLD_ANY, fallback))

    groups = {"low_rank": [(n, value(n)) for n in _OLD_LOW_RANK],
              "default": [(_OLD_ANY, old.get(_OLD_ANY, fallback))]
              + [(n, v) for n, v in old.items() if n != _OLD_ANY and n not in _OLD_LOW_RANK]}
    out: dict[str, Any] = {}
    for kind, pairs in groups.items():
        differ = sorted({str(v) for _, v in pairs})
        if len(differ) > 1:
            raise ConfigError(f"gia.{what}: the {kind} defenses {[n for n, _ in pairs]} had different values "
                              f"{differ}; a per-defense choice cannot be read as a per-capability one")
        if pairs[0][1] is not None:
            out[kind] = pairs[0][1]
    return out


def migrate_saved(data: Any) -> tuple[Any, list[str]]:
    """The config.json of a finished run folder as today's `from_dict` reads it, and one note per
    change. What older versions wrote and how it is read:
    - `gia.headline` / `gia.extra` keyed by defense name ("*" for any other): translated to the
      per-capability form (`low_rank`: the names gani, directional and gani-dp; `default`: the rest);
      defenses of one kind with different values cannot be translated (ConfigError);
    - renamed keys (`Config.RENAMED`, e.g. `AdaClipConfig.clip_norm` -> `max_grad_norm`), in every
      config section and in `defense_settings` of the built-in defenses.
    Anything else is left for `from_dict` to accept or refuse."""
    if not isinstance(data, dict):
        return data, []
    notes: list[str] = []
    gia = data.get("gia")
    if isinstance(gia, dict):
        gia = dict(gia)
        for what, fallback in (("headline", None), ("extra", [])):
            old = gia.get(what)
            # a saved per-kind choice always has both keys; anything else (an old {} included) is by name
            if isinstance(old, dict) and set(old) != {"low_rank", "default"}:
                gia[what] = _per_kind(old, what, fallback)
                notes.append(f"gia.{what}: by defense name -> by kind of release {gia[what]}")
        data = {**data, "gia": gia}
    data, renamed = AuditConfig.renamed_keys(data)
    notes += renamed
    settings = data.get("defense_settings")
    if isinstance(settings, dict):
        moved = {}
        for name, values in settings.items():
            if name in DEFENSES:
                values, inner = DEFENSES[name].config_cls.renamed_keys(values)
                notes += [f"defense_settings.{name}: {n}" for n in inner]
            moved[name] = values
        data = {**data, "defense_settings": moved}
    return data, notes


def load_profile(profile: str) -> dict[str, Any]:
    """A profile's JSON as a dict: a name of configs/ (smoke, default, paper) or a path to a .json file."""
    path = Path(profile) if profile.endswith(".json") else PROFILES / f"{profile}.json"
    if not path.exists():
        known = sorted(p.stem for p in PROFILES.glob("*.json"))
        raise ConfigError(f"--profile {profile!r}: no such profile ({path}); known: {known}")
    try:
        data: dict[str, Any] = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a profile is a JSON object, got {type(data).__name__}")
    data.setdefault("profile", path.stem)
    return data
