"""The one module of ``egoflow_warp.kernels`` that imports torch: zero-copy tensor <-> wp.array.

Conventions: the Warp device follows the tensor's device; launches go on torch's current CUDA
stream (:func:`launch_stream`) so torch and Warp work stays ordered without synchronising.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

import torch
import warp as wp

__all__ = ["init_warp", "warp_device", "to_warp", "launch_stream", "warp_scalar_type"]

_initialised = False


def init_warp() -> None:
    """``wp.init()`` once, quietly (Warp must be initialised before ``wp.from_torch``)."""
    global _initialised
    if not _initialised:
        wp.config.quiet = True
        wp.init()
        _initialised = True


def warp_device(t: torch.Tensor) -> str:
    """The Warp device string for a tensor's device (``"cpu"`` or ``"cuda:i"``)."""
    if t.device.type == "cpu":
        return "cpu"
    if t.device.type == "cuda":
        return f"cuda:{t.device.index if t.device.index is not None else torch.cuda.current_device()}"
    raise ValueError(f"unsupported device {t.device}: Warp runs on cpu and cuda")


def warp_scalar_type(dtype: torch.dtype):
    """``wp.float32`` / ``wp.float64`` for a torch float dtype."""
    if dtype == torch.float32:
        return wp.float32
    if dtype == torch.float64:
        return wp.float64
    raise ValueError(f"expected float32 or float64, got {dtype}")


def to_warp(t: torch.Tensor, dtype=None, *, requires_grad: bool = False) -> wp.array:
    """Zero-copy view of a contiguous tensor as a ``wp.array`` (``dtype`` e.g. ``wp.vec3d``).

    Non-contiguous tensors are copied once to contiguous memory first (explicitly, never a
    dtype change).
    """
    init_warp()
    if not t.is_contiguous():
        t = t.contiguous()
    return wp.from_torch(t.detach(), dtype=dtype, requires_grad=requires_grad)


@contextlib.contextmanager
def launch_stream(t: torch.Tensor) -> Iterator[None]:
    """Run Warp launches on the torch current stream of ``t``'s device (no-op on CPU)."""
    if t.device.type == "cuda":
        with wp.ScopedStream(wp.stream_from_torch(t.device)):
            yield
    else:
        yield
