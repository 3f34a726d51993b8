"""Where the networks run: ``--device cpu|cuda|auto`` for training and planning.

Everything else in odeplan follows the device of the tensors it is given (the ODE solvers
create their τ tensors on the state's device), so this is the one place that names one.
Observations and targets stay numpy arrays on the host; the planner moves them across.
"""

from __future__ import annotations

import torch

from odeplan.exceptions import UsageError

DEVICES = ("cpu", "cuda", "auto")


def resolve_device(name: str | torch.device | None = "cpu") -> torch.device:
    """The torch device of 'cpu', 'cuda', 'cuda:<index>' or 'auto' (CUDA when torch sees a
    GPU, else the CPU). Raises UsageError for an unknown name or a GPU that is not there."""
    if name is None or name == "cpu":
        return torch.device("cpu")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise UsageError(f"device must be one of {DEVICES} or 'cuda:<index>', got {name!r}") from None
    if device.type == "cpu":
        return device
    if device.type != "cuda":
        raise UsageError(f"device must be one of {DEVICES} or 'cuda:<index>', got {name!r}")
    if not torch.cuda.is_available():
        build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise UsageError(f"device {name!r}: torch {torch.__version__} ({build}) sees no GPU here; use cpu or auto")
    if device.index is not None and device.index >= torch.cuda.device_count():
        raise UsageError(f"device {name!r}: there are {torch.cuda.device_count()} GPUs here")
    return device
