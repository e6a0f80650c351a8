"""Torch helpers with no model in them."""

from __future__ import annotations


def check_device(name: str) -> str:
    """Refuse a torch device this machine cannot use, in one line, before anything loads."""
    import torch

    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        raise ValueError(f"--device: {name!r} is not a torch device; use cpu, cuda, cuda:1 or mps") from None
    backends = {
        "cuda": ("CUDA", lambda: torch.cuda.is_available(), lambda: torch.cuda.device_count()),
        "mps": ("MPS", lambda: torch.backends.mps.is_available(), lambda: 1),
        "xpu": ("XPU", lambda: hasattr(torch, "xpu") and torch.xpu.is_available(), lambda: torch.xpu.device_count()),
    }
    if device.type == "cpu":
        return name
    if device.type not in backends:
        raise ValueError(f"--device {name}: cinedub runs on cpu, cuda, mps or xpu, not {device.type}")
    label, available, count = backends[device.type]
    if not available():
        build = " (this torch build has no CUDA support)" if device.type == "cuda" and not torch.version.cuda else ""
        fix = " install a CUDA build of torch (README, Install) or" if build else ""
        raise ValueError(f"--device {name}: {label} is not available here{build};{fix} use --device cpu")
    if device.index is not None and device.index >= count():
        raise ValueError(f"--device {name}: there are only {count()} {label} device(s) (0 to {count() - 1})")
    return name
