"""What a defense may declare tunable, as data (`Defense.tunables`): `Tunable`, and the declarations
the built-ins share. Public-data tuning (pipeline/tune.py; docs/defenses.md section 6) searches them.
"""
from __future__ import annotations

import dataclasses

from core.config import Config, require

TRAIN_TUNABLE = ("lr", "batch_size")  # the training settings a defense may tune, as "train.<field>"


@dataclasses.dataclass(frozen=True, kw_only=True)
class Tunable(Config):
    """One hyperparameter a defense declares tunable, and the values public-data tuning may try
    (pipeline/tune.py; docs/defenses.md section 6).

    key: a field of the defense's config, or "train.lr" / "train.batch_size" (the training loop's
    learning rate and expected batch size; a DP defense calibrates its noise to the batch it trains
    with, so a batch-size trial is accounted at its own sampling rate);
    values: the declared grid, in the order the search lists it; label: its short name in the
    table's `tuned` column ("C" for max_grad_norm). Whether each value is in the key's domain is
    checked against the config class it belongs to, when a run is configured.
    """

    key: str
    values: tuple[float | int | str, ...]
    label: str = ""

    def validate(self) -> None:
        require(isinstance(self.key, str) and bool(self.key), self, "key", self.key, "name a config field")
        if self.key.startswith("train."):
            require(self.key[len("train."):] in TRAIN_TUNABLE, self, "key", self.key,
                    f"a training setting must be one of {[f'train.{k}' for k in TRAIN_TUNABLE]}")
        require(len(self.values) > 0, self, "values", self.values, f"the range of {self.key!r} is empty")
        require(len(set(self.values)) == len(self.values), self, "values", self.values,
                f"the range of {self.key!r} repeats a value")

    @property
    def short(self) -> str:
        return self.label or self.key.removeprefix("train.")


# shared declarations (a plug-in may reuse them): the learning rate every built-in tunes, and the
# clipping norm of the per-row clipping defenses; both grids span the scales where the `default`
# profile's DP-SGD went from clipping every row 45-fold to clipping few (docs/defenses.md section 6)
LEARNING_RATE = Tunable(key="train.lr", values=(1e-3, 3e-3, 1e-2, 3e-2), label="lr")
CLIP_NORM = Tunable(key="max_grad_norm", values=(1.0, 4.0, 16.0, 64.0), label="C")
