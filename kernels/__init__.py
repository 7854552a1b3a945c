"""NVIDIA Warp kernels (CPU and CUDA, float32 and float64), importable as ``egoflow_warp.kernels``.

This sub-package depends only on warp and numpy (plus torch in :mod:`.torch_bridge`), never on
the rest of ``egoflow_warp``, so it can be lifted into another sampler as it is.
"""

from typing import Any

__all__ = ["selective_scan", "selective_scan_forward", "selective_scan_backward"]

_LAZY = {
    "selective_scan": ".torch_bridge",  # imports torch, so only on first use (PEP 562)
    "selective_scan_forward": ".scan",
    "selective_scan_backward": ".scan",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
