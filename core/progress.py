"""How far a long phase is, reported as log records: library code reports, only the CLI draws.

A phase (one model's epochs, a backend's tasks) is a `Progress`: it sends a `Tick` to the
`PROGRESS_LOGGER` logger at its start, after every unit of work and when it ends. Nothing is drawn
here. The CLI (run_audit.py) attaches a handler that turns the ticks of each phase into one
progress bar on a terminal; without that handler a tick is a DEBUG record, below the CLI's
levels (`--verbose` is INFO, where training already logs a line per epoch), so it is dropped,
also in worker processes, whose loggers get the driver's root and status levels but not its
handler. A tick costs one `isEnabledFor` check when nobody listens.
"""
from __future__ import annotations

import dataclasses
import itertools
import logging

PROGRESS_LOGGER = "progress"
_log = logging.getLogger(PROGRESS_LOGGER)
_phases = itertools.count()  # a phase id, unique within the process


@dataclasses.dataclass(frozen=True)
class Tick:
    """One report of one phase: `done` of `total` units, an optional note ("train 0.41 val 0.43"),
    and whether the phase has ended (finished, or left early by an exception)."""

    phase: int
    desc: str
    done: int
    total: int
    note: str = ""
    ended: bool = False


class Progress:
    """One phase's progress: `advance()` after each unit of work, `end()` (or leave the `with`
    block) when the phase is over, finished or not."""

    def __init__(self, desc: str, total: int) -> None:
        if total < 0:
            raise ValueError(f"progress total must be >= 0, got {total}")
        self.desc, self.total, self.done = desc, int(total), 0
        self.phase = next(_phases)
        self._ended = False
        self._send("")

    def advance(self, n: int = 1, *, note: str = "") -> None:
        self.done += int(n)
        self._send(note)

    def end(self) -> None:
        if not self._ended:
            self._ended = True
            self._send("")

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.end()

    def _send(self, note: str) -> None:
        if _log.isEnabledFor(logging.DEBUG):
            tick = Tick(self.phase, self.desc, self.done, self.total, note, self._ended)
            _log.debug("%s: %d/%d%s%s", self.desc, self.done, self.total, f" ({note})" if note else "",
                      " ended" if self._ended else "", extra={"tick": tick})

