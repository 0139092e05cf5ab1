"""The Ray backend's stop (core/backends/ray.py `_cancel`) against a stand-in for Ray whose cancels can
be lost, as Ray's are when a cancel reaches a task while it is being handed to a worker. No Ray needed."""
from __future__ import annotations

import logging

import pytest

from core.backends.ray import _cancel


class _LossyRay:
    """`cancel` ends a task unless that task still has cancels to lose; `wait` splits ended from running."""

    def __init__(self, lost: dict[str, int]) -> None:
        self.lost = dict(lost)
        self.ended: set[str] = set()
        self.cancels: dict[str, int] = {r: 0 for r in lost}

    def cancel(self, ref: str, *, force: bool, recursive: bool) -> None:
        assert force and recursive  # a running task is killed, and so are the tasks it started
        self.cancels[ref] += 1
        if ref in self.ended:
            return
        if self.lost[ref] > 0:
            self.lost[ref] -= 1
            return
        self.ended.add(ref)

    def wait(self, refs: list[str], *, num_returns: int, timeout: float) -> tuple[list[str], list[str]]:
        assert num_returns == len(refs) and timeout > 0  # waits for all, never forever
        return [r for r in refs if r in self.ended], [r for r in refs if r not in self.ended]


def test_a_lost_cancel_is_repeated_until_the_task_ends() -> None:
    ray = _LossyRay({"a": 0, "b": 2})
    assert _cancel(ray, ["a", "b"], within_s=5.0) == []
    assert ray.ended == {"a", "b"}
    assert ray.cancels == {"a": 1, "b": 3}  # once for the task that stopped, again only for the one that did not


@pytest.mark.parametrize("refs", [[], ["a"]])
def test_nothing_is_cancelled_twice_once_it_has_ended(refs: list[str]) -> None:
    ray = _LossyRay({r: 0 for r in refs})
    assert _cancel(ray, refs, within_s=5.0) == []
    assert all(n == 1 for n in ray.cancels.values())


def test_a_task_that_never_stops_is_returned_and_logged(caplog: pytest.LogCaptureFixture) -> None:
    ray = _LossyRay({"a": 0, "stuck": 10**9})
    with caplog.at_level(logging.WARNING, logger="core.backends.ray"):
        assert _cancel(ray, ["a", "stuck"], within_s=0.05) == ["stuck"]
    assert ray.cancels["stuck"] > 1 and ray.cancels["a"] == 1
    assert "1 task(s) did not stop" in caplog.text
