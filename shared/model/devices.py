"""Which torch device a setting means - one meaning of ``auto`` for the whole project: CUDA when
torch sees a GPU, else the CPU. (The optimizer adds one choice on top: ``numpy``, its fast
single-thread core, which ``auto`` picks instead of torch's CPU device.) torch is imported lazily."""

from __future__ import annotations


def torch_device(name: str) -> str:
    """``auto``: ``cuda`` if torch sees a GPU, else ``cpu``; any other name must be a torch device
    that exists here (``ValueError`` saying why not)."""
    try:
        import torch
    except ImportError:
        raise ValueError(f"device {name!r} needs torch, which is not installed") from None
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(name)
    except RuntimeError as err:
        raise ValueError(f"device {name!r} is not a torch device: {err}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} but torch sees no CUDA device (use 'auto' to fall back to the CPU)")
    return str(dev)
