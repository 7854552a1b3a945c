"""Per-channel affine normalisation of 9-D trajectories, saved with checkpoints.

``normalize(x) = (x - mean) / std`` and ``denormalize(x) = x * std + mean`` over the last dim
(9 = ``[p(3), r6(6)]``), for any leading dims, differentiable with torch autograd. Statistics
are fitted once on the training trajectories and stored as safetensors (``mean``, ``std``) plus
a JSON sidecar (format name, version, fit metadata), never pickle.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from ..checks import check_positive, check_tensor
from ..io import atomic_write_bytes, atomic_write_json

__all__ = ["Normalizer"]

_FORMAT = "egoflow_warp.normalizer"
_VERSION = 1
_DIM = 9


class Normalizer:
    """Affine per-channel normaliser for ``(..., 9)`` trajectories.

    Attributes ``mean`` and ``std`` are float tensors of shape ``(9,)``; ``std > 0``.
    Use :meth:`fit` to compute them from training data and :meth:`to` to move them.
    """

    def __init__(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        check_tensor("mean", mean, (_DIM,))
        check_tensor("std", std, (_DIM,))
        if mean.dtype != std.dtype or mean.device != std.device:
            raise ValueError(f"mean, std: expected one dtype and device, got {mean.dtype}/{mean.device} and {std.dtype}/{std.device}")
        if bool((std <= 0).any()):
            raise ValueError(f"std: expected every entry > 0, got {std.tolist()}")
        self.mean = mean
        self.std = std

    # ------------------------------------------------------------------ fitting
    @classmethod
    def fit(cls, trajectories: torch.Tensor, *, min_std: float = 1e-2) -> "Normalizer":
        """Per-channel mean and std over every frame of ``trajectories (N, T, 9)``.

        ``std`` is clamped below at ``min_std`` (metres for positions, unitless for r6) so that
        a channel that barely varies (e.g. an r6 entry of always-upright objects) is not blown up.
        Statistics are computed in float64 and returned in the input's dtype.
        """
        check_tensor("trajectories", trajectories, ("N", "T", _DIM))
        check_positive("min_std", min_std)
        if trajectories.shape[0] * trajectories.shape[1] < 2:
            raise ValueError(f"trajectories: need at least 2 frames to fit, got shape {tuple(trajectories.shape)}")
        flat = trajectories.reshape(-1, _DIM).double()
        mean = flat.mean(0)
        std = flat.std(0, unbiased=False).clamp_min(min_std)
        return cls(mean.to(trajectories.dtype), std.to(trajectories.dtype))

    @classmethod
    def identity(cls, *, dtype: torch.dtype = torch.float32, device=None) -> "Normalizer":
        """``mean = 0, std = 1`` (no-op)."""
        return cls(torch.zeros(_DIM, dtype=dtype, device=device), torch.ones(_DIM, dtype=dtype, device=device))

    # ------------------------------------------------------------------ transforms
    def _check(self, x: torch.Tensor) -> None:
        check_tensor("x", x, ("...", _DIM), finite=False)
        if x.device != self.mean.device:
            raise ValueError(f"x: on {x.device}, but the normalizer is on {self.mean.device} (use .to())")

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """``(x - mean) / std`` for ``x (..., 9)``."""
        self._check(x)
        return (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        """``x * std + mean`` for ``x (..., 9)`` (the inverse of :meth:`normalize`)."""
        self._check(x)
        return x * self.std.to(x.dtype) + self.mean.to(x.dtype)

    def to(self, device=None, dtype: torch.dtype | None = None) -> "Normalizer":
        """A copy on ``device`` / in ``dtype``."""
        kw: dict[str, Any] = {"device": device}
        if dtype is not None:
            kw["dtype"] = dtype
        return Normalizer(self.mean.to(**kw), self.std.to(**kw))

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, torch.Tensor]:
        """``{"mean": (9,), "std": (9,)}`` (CPU copies), e.g. to store inside a checkpoint."""
        return {"mean": self.mean.detach().cpu().clone(), "std": self.std.detach().cpu().clone()}

    @classmethod
    def from_state_dict(cls, state: dict[str, torch.Tensor]) -> "Normalizer":
        """Inverse of :meth:`state_dict`."""
        if not isinstance(state, dict) or not {"mean", "std"} <= set(state):
            raise ValueError(f"state: expected a dict with 'mean' and 'std', got {type(state).__name__} with keys {sorted(state) if isinstance(state, dict) else None}")
        return cls(state["mean"], state["std"])

    def save(self, path: str | os.PathLike) -> None:
        """Write ``path`` (safetensors: mean, std) and ``path + '.json'`` (format, version), atomically."""
        path = Path(path)
        atomic_write_bytes(path, st_save({k: v.contiguous() for k, v in self.state_dict().items()}))
        atomic_write_json(_sidecar(path), {"format": _FORMAT, "version": _VERSION, "dim": _DIM, "dtype": str(self.mean.dtype).replace("torch.", "")})

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Normalizer":
        """Read a file written by :meth:`save`; refuses unknown formats/versions and corrupt files."""
        path = Path(path)
        side = _sidecar(path)
        try:
            meta = json.loads(side.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{side}: cannot read the normalizer sidecar ({exc})") from exc
        if not isinstance(meta, dict) or meta.get("format") != _FORMAT or meta.get("version") != _VERSION:
            got = (meta.get("format"), meta.get("version")) if isinstance(meta, dict) else (type(meta).__name__, None)
            raise ValueError(f"{side}: expected format {_FORMAT!r} version {_VERSION}, got {got[0]!r} version {got[1]!r}")
        try:
            state = st_load(path.read_bytes())
        except Exception as exc:  # safetensors raises its own error types for corrupt headers
            raise ValueError(f"{path}: not a readable safetensors file ({exc})") from exc
        return cls.from_state_dict(state)

    def __repr__(self) -> str:
        return f"Normalizer(mean={[round(v, 4) for v in self.mean.tolist()]}, std={[round(v, 4) for v in self.std.tolist()]})"


def _sidecar(path: Path) -> Path:
    return path.with_name(path.name + ".json")
