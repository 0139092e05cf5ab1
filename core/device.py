"""The compute device of a run: `--device auto|cpu|cuda[:N]` (docs/architecture.md section 8).

`resolve_device` turns the flag into the device the run uses, before any work starts, so that
config.json records what ran (``auto`` becomes ``cuda:0`` or ``cpu``) and an absent GPU is bad
input (exit 2), never a silent fall-back to the CPU. Everything privacy-relevant stays in fp32 or
better on every device: nothing here enables autocast or TF32.
"""
from __future__ import annotations

import re

import torch

from core.errors import InputError

_SPEC = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


class DeviceError(InputError):
    """The device asked for does not exist on this machine."""


def valid_spec(spec: str) -> bool:
    """Whether `spec` is spelt auto, cpu, cuda or cuda:N (existence is `resolve_device`'s check)."""
    return isinstance(spec, str) and bool(_SPEC.match(spec))


def resolve_device(spec: str) -> str:
    """The concrete device of `spec`: "cpu" or "cuda:N"; DeviceError when CUDA is asked for and absent."""
    if not valid_spec(spec):
        raise DeviceError(f"--device {spec!r}: expected auto, cpu, cuda or cuda:N")
    if spec == "cpu":
        return "cpu"
    available = torch.cuda.is_available()
    if spec == "auto":
        return "cuda:0" if available else "cpu"
    if not available:
        raise DeviceError(f"--device {spec}: this machine has no usable CUDA device (torch {torch.__version__}, "
                          f"CUDA build {torch.version.cuda or 'none'}); use --device cpu or auto")
    index = int(spec.partition(":")[2] or 0)
    count = torch.cuda.device_count()
    if index >= count:
        raise DeviceError(f"--device {spec}: only {count} CUDA device(s) here (cuda:0..cuda:{count - 1})")
    return f"cuda:{index}"


def device_kind(spec: str) -> str:
    """What a cache key records of a device: its kind ("cpu", "cuda"); two GPUs of one kind compute alike."""
    return spec.split(":")[0]


def model_device(module: torch.nn.Module) -> torch.device:
    """Where a model's parameters live (attacks follow the model they are given)."""
    for p in module.parameters():
        return p.device
    return torch.device("cpu")
