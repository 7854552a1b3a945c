"""Mamba (selective state-space) block and its bidirectional form, on the Warp selective scan.

The block follows Gu & Dao (2023), "Mamba: Linear-Time Sequence Modeling with Selective State
Spaces" (the ``Mamba`` module of state-spaces/mamba): input projection to ``(x, z)``, causal
depthwise conv1d + SiLU on ``x``, input-dependent ``(dt, B, C)`` from ``x``, the selective scan
``h[t] = exp(dt A) h[t-1] + dt B u``, ``y = C h + D u``, gated by ``silu(z)``, output
projection.  The scan runs through :func:`egoflow_warp.kernels.selective_scan` (Warp, CPU and
CUDA), the sequential torch reference, or mamba-ssm's CUDA kernel when that is installed.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass
from typing import Callable

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["MambaConfig", "Mamba", "BiMamba", "SCAN_IMPLS", "available_scan_impls"]

#: every scan implementation name (``"mamba_ssm"`` only works where that package imports, on CUDA)
SCAN_IMPLS = ("warp", "reference", "mamba_ssm")


def _mamba_ssm_scan() -> Callable | None:
    try:  # optional comparison peer, never a dependency
        from mamba_ssm.ops.selective_scan_interface import selective_scan_fn
    except Exception:  # ImportError, or a broken CUDA build raising at import
        return None
    return selective_scan_fn


def available_scan_impls() -> tuple[str, ...]:
    """The scan implementations usable here (``"mamba_ssm"`` needs the package and CUDA)."""
    impls = ["warp", "reference"]
    if torch.cuda.is_available() and _mamba_ssm_scan() is not None:
        impls.append("mamba_ssm")
    return tuple(impls)


def _scan_fn(impl: str) -> Callable:
    if impl == "warp":
        from egoflow_warp.kernels import selective_scan

        # no NaN/Inf pass over the 8 inputs (and host sync) on every call: inside a model they are
        # intermediate activations; the model's inputs and the training loss are checked where
        # they enter / leave (about 2.5% of a small layer's forward+backward on the CPU, profiled)
        return functools.partial(selective_scan, check_finite=False)
    if impl == "reference":
        from egoflow_warp.reference import selective_scan_ref

        return selective_scan_ref
    if impl == "mamba_ssm":
        fn = _mamba_ssm_scan()
        if fn is None:
            raise ValueError("scan_impl: 'mamba_ssm' requested but mamba_ssm is not importable")
        return fn
    raise ValueError(f"scan_impl: expected one of {SCAN_IMPLS}, got {impl!r}")


@dataclass
class MambaConfig:
    """Hyper-parameters of one :class:`Mamba` block (defaults of the reference implementation).

    ``dt_rank=None`` means ``ceil(d_model / 16)``.  ``dt_min``/``dt_max`` (seconds of the
    discretisation, unitless here) bound the initial step ``dt = softplus(dt_proj.bias)``, drawn
    log-uniformly and floored at ``dt_init_floor``.  EgoFlow's paper scale uses ``d_state=256``.
    """

    d_model: int
    d_state: int = 16
    d_conv: int = 4
    expand: int = 2
    dt_rank: int | None = None
    dt_min: float = 1e-3
    dt_max: float = 0.1
    dt_init_floor: float = 1e-4
    dt_scale: float = 1.0
    conv_bias: bool = True
    bias: bool = False
    scan_impl: str = "warp"

    def __post_init__(self) -> None:
        for name in ("d_model", "d_state", "d_conv", "expand"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected an int >= 1, got {value!r}")
        if self.dt_rank is not None and (isinstance(self.dt_rank, bool) or not isinstance(self.dt_rank, int) or self.dt_rank < 1):
            raise ValueError(f"dt_rank: expected an int >= 1 or None, got {self.dt_rank!r}")
        if not (0 < self.dt_init_floor and 0 < self.dt_min <= self.dt_max):
            raise ValueError(f"dt_min/dt_max/dt_init_floor: expected 0 < dt_min <= dt_max and floor > 0, got {self.dt_min}, {self.dt_max}, {self.dt_init_floor}")
        if self.scan_impl not in SCAN_IMPLS:
            raise ValueError(f"scan_impl: expected one of {SCAN_IMPLS}, got {self.scan_impl!r}")

    @property
    def d_inner(self) -> int:
        return self.expand * self.d_model

    @property
    def resolved_dt_rank(self) -> int:
        return self.dt_rank if self.dt_rank is not None else math.ceil(self.d_model / 16)

    def to_dict(self) -> dict:
        return asdict(self)


class Mamba(nn.Module):
    """Causal Mamba block: ``(batch, L, d_model) -> (batch, L, d_model)``.

    Output at time ``t`` depends on inputs at times ``<= t`` only (causal conv + forward scan).
    """

    def __init__(self, config: MambaConfig, *, device=None, dtype=None) -> None:
        super().__init__()
        self.config = config
        c = config
        kw = {"device": device, "dtype": dtype}
        d_inner, dt_rank = c.d_inner, c.resolved_dt_rank
        self.in_proj = nn.Linear(c.d_model, 2 * d_inner, bias=c.bias, **kw)
        self.conv1d = nn.Conv1d(d_inner, d_inner, kernel_size=c.d_conv, groups=d_inner, padding=c.d_conv - 1, bias=c.conv_bias, **kw)
        self.x_proj = nn.Linear(d_inner, dt_rank + 2 * c.d_state, bias=False, **kw)
        self.dt_proj = nn.Linear(dt_rank, d_inner, bias=True, **kw)
        self.A_log = nn.Parameter(torch.empty(d_inner, c.d_state, **kw))
        self.D = nn.Parameter(torch.empty(d_inner, **kw))
        self.out_proj = nn.Linear(d_inner, c.d_model, bias=c.bias, **kw)
        self.reset_ssm_parameters()
        self._scan = _scan_fn(c.scan_impl)

    @torch.no_grad()
    def reset_ssm_parameters(self, generator: torch.Generator | None = None) -> None:
        """Standard initialisation of ``dt_proj``, ``A_log`` (S4D-real) and ``D``.

        ``dt_proj.weight ~ U(-s, s)`` with ``s = dt_scale / sqrt(dt_rank)``; ``dt_proj.bias`` is
        the inverse softplus of ``dt ~ exp(U(log dt_min, log dt_max))`` (floored), so the initial
        steps span ``[dt_min, dt_max]``; ``A = -exp(A_log) = -(1, 2, ..., d_state)`` per channel
        (S4D-real); ``D = 1``.
        """
        c = self.config
        std = c.resolved_dt_rank ** -0.5 * c.dt_scale
        w = self.dt_proj.weight
        w.copy_((torch.rand(w.shape, generator=generator, dtype=torch.float64) * 2 - 1) * std)
        u = torch.rand(c.d_inner, generator=generator, dtype=torch.float64)
        dt = torch.exp(u * (math.log(c.dt_max) - math.log(c.dt_min)) + math.log(c.dt_min)).clamp(min=c.dt_init_floor)
        self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))  # softplus(bias) = dt
        a = torch.arange(1, c.d_state + 1, dtype=torch.float64).repeat(c.d_inner, 1)  # (d_inner, N)
        self.A_log.copy_(torch.log(a))
        self.D.fill_(1.0)

    def forward(self, hidden: torch.Tensor) -> torch.Tensor:
        """``hidden`` (batch, L, d_model) -> (batch, L, d_model)."""
        if hidden.dim() != 3 or hidden.shape[-1] != self.config.d_model:
            raise ValueError(f"hidden: expected shape (batch, L, {self.config.d_model}), got {tuple(hidden.shape)}")
        c = self.config
        length = hidden.shape[1]
        xz = self.in_proj(hidden).transpose(1, 2)  # (B, 2*E, L)
        x, z = xz.chunk(2, dim=1)  # (B, E, L) each
        x = F.silu(self.conv1d(x)[..., :length])  # causal: drop the right padding
        x_dbl = self.x_proj(x.transpose(1, 2))  # (B, L, R + 2N)
        dt, B, C = torch.split(x_dbl, [c.resolved_dt_rank, c.d_state, c.d_state], dim=-1)
        delta = (dt @ self.dt_proj.weight.t()).transpose(1, 2)  # (B, E, L), bias added in the scan
        B = B.transpose(1, 2).contiguous()  # (B, N, L)
        C = C.transpose(1, 2).contiguous()  # (B, N, L)
        A = -torch.exp(self.A_log)  # (E, N), < 0
        if c.scan_impl == "warp" and x.dtype != A.dtype:
            # under autocast (bf16 on CUDA) the projections come out in half precision; the Warp
            # scan runs in the parameters' float32 (its kernels compile for float32/float64 only)
            x, delta, B, C, z = (v.to(A.dtype) for v in (x, delta, B, C, z))
        y = self._scan(
            x, delta, A, B, C, self.D, z, delta_bias=self.dt_proj.bias, delta_softplus=True,
        )  # (B, E, L); the Warp scan reads x (dim-major), delta and z (time-major views) in place: no copies
        return self.out_proj(y.transpose(1, 2))  # (B, L, d_model)


class BiMamba(nn.Module):
    """Bidirectional Mamba: ``0.5 * (fwd(x) + flip(bwd(flip(x))))``, ``(batch, L, d) -> (batch, L, d)``.

    Two independent :class:`Mamba` blocks (own parameters: past and future context follow
    different dynamics); the second reads the sequence time-reversed, and its output is
    reversed back, so the output at ``t`` sees inputs at every time.  They are combined by
    the mean rather than a concatenation + projection: no extra parameters, and the output
    keeps the scale of a single direction (the sum of two independent terms would double the
    variance at initialisation).  This is the "average" combination of Vision Mamba.
    """

    def __init__(self, config: MambaConfig, *, device=None, dtype=None) -> None:
        super().__init__()
        self.config = config
        self.forward_mamba = Mamba(config, device=device, dtype=dtype)
        self.backward_mamba = Mamba(config, device=device, dtype=dtype)

    def forward(self, hidden: torch.Tensor) -> torch.Tensor:
        """``hidden`` (batch, L, d_model) -> (batch, L, d_model)."""
        fwd = self.forward_mamba(hidden)  # (B, L, D)
        bwd = self.backward_mamba(hidden.flip(1)).flip(1)  # (B, L, D)
        return 0.5 * (fwd + bwd)
