"""Sequential torch reference of the selective scan (the oracle of ``egoflow_warp.kernels.selective_scan``).

Same signature and semantics as :func:`egoflow_warp.kernels.selective_scan` (mamba-ssm's
``selective_scan_fn`` / ``selective_scan_ref``), written as a plain loop over time for clarity;
autograd gives its gradients.  Memory: materialises ``exp(delta * A)`` and ``delta * B * u`` as
``(batch, dim, L, N)`` tensors.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["selective_scan_ref"]


def selective_scan_ref(
    u: torch.Tensor,
    delta: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    D: torch.Tensor | None = None,
    z: torch.Tensor | None = None,
    delta_bias: torch.Tensor | None = None,
    delta_softplus: bool = False,
    return_last_state: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """``y`` (batch, dim, L), or ``(y, last_state (batch, dim, N))`` when ``return_last_state``.

    ``u, delta, z: (batch, dim, L)``; ``A: (dim, N)``; ``B, C: (batch, N, L)``;
    ``D, delta_bias: (dim,)``.  ``dt = softplus(delta + delta_bias)``,
    ``h[t] = exp(dt[t] A) h[t-1] + dt[t] B[:, t] u[t]`` from ``h[-1] = 0``,
    ``y[t] = C[:, t] . h[t] + D u[t]``, then ``y * silu(z)``.
    """
    dt = delta if delta_bias is None else delta + delta_bias[:, None]
    if delta_softplus:
        dt = F.softplus(dt)
    batch, dim, length = u.shape
    decay = torch.exp(torch.einsum("bdl,dn->bdln", dt, A))  # (B, D, L, N)
    drive = torch.einsum("bdl,bnl,bdl->bdln", dt, B, u)  # (B, D, L, N)
    h = u.new_zeros(batch, dim, A.shape[1])  # (B, D, N)
    ys = []
    for t in range(length):
        h = decay[:, :, t] * h + drive[:, :, t]
        ys.append(torch.einsum("bdn,bn->bd", h, C[:, :, t]))  # (B, D)
    y = torch.stack(ys, dim=2)  # (B, D, L)
    if D is not None:
        y = y + D[:, None] * u
    if z is not None:
        y = y * F.silu(z)
    return (y, h) if return_last_state else y
