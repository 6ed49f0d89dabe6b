"""The ``--device`` check: a torch device that exists on this machine, or a ConfigError saying so."""

from __future__ import annotations

from dsdtool.errors import ConfigError


def require_device(device: str, flag: str = "--device"):
    """``torch.device(device)``; ConfigError naming ``flag`` if it is not a device or CUDA is absent."""
    import torch  # lazily: importing this module stays cheap

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ConfigError(f"{flag}: {device!r} is not a torch device ({exc}); use cpu or cuda") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"{flag} {device}: CUDA is not available on this machine; use {flag} cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(f"{flag} {device}: this machine has {torch.cuda.device_count()} CUDA device(s); "
                              f"use cuda:0..cuda:{torch.cuda.device_count() - 1}")
    return dev
