"""Errors that the CLI maps to exit codes (docs/architecture.md section 7)."""
from __future__ import annotations


class InputError(ValueError):
    """Bad user input (config value, dataset file, CLI flag). The CLI exits 2 with the message."""


class ConfigError(InputError):
    """A config value or key is invalid; the message names the field and the bad value."""


class DataError(InputError):
    """A dataset file is missing or malformed; the message names the file and the problem."""


class PluginError(InputError):
    """A user plug-in file is missing, fails to import, or registers something that is not a defense."""


class TrainingDiverged(RuntimeError):
    """The training loss became NaN or infinite. The model is not cached; the job reports the
    divergence as its row's result (pipeline/job.py) instead of stopping the run.

    model: which model ("target", "shadow 4", "audit"); epoch and step: 1-based, where the loss left
    the finite numbers; loss: its value there."""

    def __init__(self, message: str, model: str = "", epoch: int = 0, step: int = 0,
                 loss: float = float("nan")) -> None:
        super().__init__(message)
        self.model, self.epoch, self.step, self.loss = model, epoch, step, loss

    def __reduce__(self) -> tuple:  # keep the fields across processes (pickle calls cls(*args))
        return type(self), (str(self), self.model, self.epoch, self.step, self.loss)

    @property
    def where(self) -> str:
        """'shadow 4 at epoch 5, step 115 (loss nan)': the row's `diverged` cell."""
        return f"{self.model or 'a model'} at epoch {self.epoch}, step {self.step} (loss {self.loss:g})"
