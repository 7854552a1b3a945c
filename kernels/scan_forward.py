"""Warp kernels of the sequential selective-scan forward (the CPU schedule; float32 and float64).

Recurrence, per lane ``(b, d, n)`` (batch, channel, state), with ``h[-1] = 0``::

    h[t] = exp(dt[t] * A[d, n]) * h[t-1] + dt[t] * B[b, n, t] * u[t]
    y[t] = sum_n C[b, n, t] * h[t]  (+ D[d] * u[t]) (* silu(z[t]))

Layouts (all C-contiguous) are **time-major** inside the kernels: ``u, dt, z, y: (batch, L, dim)``;
``A: (dim, N)``; ``B, C: (batch, N, L)``.  :data:`scan_output` gives each thread one
``(b, state group, d)`` and walks the whole sequence: ``STATE_GROUP`` states live in registers
(unrolled loop), their ``C . h`` sum is formed in-thread, and the groups of one channel are summed by
:data:`scan_finish` from a ``(n_groups, batch, L, dim)`` buffer (deterministic, no atomics).  Warp
runs a CPU launch on one thread, so this one pass per lane group does the least work there; the GPU
schedule is :mod:`.scan_gpu`.  :func:`softplus`, :func:`sigmoid` and :func:`step_grad` are shared
with the other scan modules.
"""

from __future__ import annotations

from typing import Any

import warp as wp

__all__ = [
    "STATE_GROUP",
    "WINDOW",
    "delta_prepare",
    "gate_slope",
    "scan_output",
    "sigmoid",
    "softplus",
    "step_grad",
    "scan_finish",
]

# the adjoints are the explicit kernels of .scan_backward: don't build Warp's generated ones
wp.set_module_options({"enable_backward": False})

#: states per thread in :data:`scan_output` (registers; the unrolled inner loop)
STATE_GROUP = wp.constant(16)
#: steps per checkpoint window of the backward (see :mod:`.scan_backward`): the forward can save
#: the state before every window, ``h_ckpt[b, w] = h[w * WINDOW - 1]`` (zero for ``w = 0``)
WINDOW = wp.constant(16)

@wp.func
def softplus(x: Any):
    """``log(1 + exp(x))`` without overflow; equals ``x`` above 20 like ``torch.nn.functional.softplus``."""
    if x > type(x)(20.0):
        return x
    if x < type(x)(-20.0):
        return wp.exp(x)
    return wp.log(type(x)(1.0) + wp.exp(x))


@wp.func
def step_grad(grad: Any, delta: wp.array3d(dtype=Any), delta_bias: wp.array(dtype=Any), has_bias: int,
              use_softplus: int, b: int, t: int, d: int):
    """dL/d delta[b, t, d] from ``grad`` = dL/d dt through ``dt = softplus(delta + bias)`` (when on)."""
    if use_softplus == 0:
        return grad
    raw = delta[b, t, d]
    if has_bias != 0:
        raw = raw + delta_bias[d]
    if raw > type(grad)(20.0):  # softplus is the identity there (torch's threshold)
        return grad
    return grad * sigmoid(raw)


@wp.func
def sigmoid(x: Any):
    """``1 / (1 + exp(-x))``; exp overflow gives the exact limit 0, never NaN."""
    return type(x)(1.0) / (type(x)(1.0) + wp.exp(-x))


@wp.func
def gate_slope(z: Any, y_pre: Any):
    """``d (y_pre * silu(z)) / dz`` (the gate's derivative, for both backward schedules)."""
    s = sigmoid(z)
    return y_pre * s * (type(z)(1.0) + z * (type(z)(1.0) - s))


@wp.kernel
def delta_prepare(
    delta: wp.array3d(dtype=Any),  # (B, L, D)
    delta_bias: wp.array(dtype=Any),  # (D,) or empty
    has_bias: int,
    use_softplus: int,
    dt: wp.array3d(dtype=Any),  # (B, L, D) out: effective step
):
    """``dt = softplus(delta + delta_bias)`` (each part only when asked)."""
    b, t, d = wp.tid()
    v = delta[b, t, d]
    if has_bias != 0:
        v = v + delta_bias[d]
    if use_softplus != 0:
        v = softplus(v)
    dt[b, t, d] = v


@wp.kernel
def scan_output(
    u: wp.array3d(dtype=Any),  # (B, L, D)
    dt: wp.array3d(dtype=Any),  # (B, L, D)
    A: wp.array2d(dtype=Any),  # (D, N)
    Bm: wp.array3d(dtype=Any),  # (B, N, L)
    Cm: wp.array3d(dtype=Any),  # (B, N, L)
    y_part: wp.array4d(dtype=Any),  # (nG, B, L, D) out: sum over the group's states of C h
    last_state: wp.array3d(dtype=Any),  # (B, D, N) out when want_last != 0
    want_last: int,
    h_ckpt: wp.array4d(dtype=Any),  # (B, nW, N, D) out when want_ckpt != 0: state before each window
    want_ckpt: int,
):
    """One thread per (b, group of STATE_GROUP states, d) over the whole sequence; states in registers."""
    b, g, d = wp.tid()
    L = u.shape[1]
    N = A.shape[1]
    n0 = g * STATE_GROUP
    h = wp.vector(dtype=u.dtype, length=STATE_GROUP)
    a = wp.vector(dtype=u.dtype, length=STATE_GROUP)
    for k in range(STATE_GROUP):
        n = n0 + k
        if n < N:
            a[k] = A[d, n]
    for t in range(L):
        if want_ckpt != 0 and t % WINDOW == 0:
            for k in range(STATE_GROUP):
                if n0 + k < N:
                    h_ckpt[b, t // WINDOW, n0 + k, d] = h[k]
        dtv = dt[b, t, d]
        du = dtv * u[b, t, d]
        acc = u.dtype(0.0)
        for k in range(STATE_GROUP):
            n = n0 + k
            if n < N:
                hk = wp.exp(dtv * a[k]) * h[k] + du * Bm[b, n, t]
                h[k] = hk
                acc += Cm[b, n, t] * hk
        y_part[g, b, t, d] = acc
    if want_last != 0:
        for k in range(STATE_GROUP):
            n = n0 + k
            if n < N:
                last_state[b, d, n] = h[k]


@wp.kernel
def scan_finish(
    y_part: wp.array4d(dtype=Any),  # (nG, B, L, D)
    u: wp.array3d(dtype=Any),  # (B, L, D)
    D: wp.array(dtype=Any),  # (D,) or empty
    has_D: int,
    z: wp.array3d(dtype=Any),  # (B, L, D) or empty
    has_z: int,
    y_pre: wp.array3d(dtype=Any),  # (B, L, D) out when want_pre: the output before gating (for the backward)
    want_pre: int,
    y: wp.array3d(dtype=Any),  # (B, L, D) out
):
    """``y = (sum_g y_part[g] + D u) * silu(z)``."""
    b, t, d = wp.tid()
    s = u.dtype(0.0)
    for g in range(y_part.shape[0]):
        s += y_part[g, b, t, d]
    if has_D != 0:
        s += D[d] * u[b, t, d]
    if want_pre != 0:
        y_pre[b, t, d] = s
    if has_z != 0:
        zv = z[b, t, d]
        s = s * zv * sigmoid(zv)
    y[b, t, d] = s


def _declare_overloads() -> None:
    """Declare both float overloads up front so each module compiles once per device."""
    for scalar in (wp.float32, wp.float64):
        a1, a2, a3, a4 = (wp.array(dtype=scalar), wp.array2d(dtype=scalar), wp.array3d(dtype=scalar), wp.array4d(dtype=scalar))
        wp.overload(delta_prepare, {"delta": a3, "delta_bias": a1, "dt": a3})
        wp.overload(
            scan_output,
            {"u": a3, "dt": a3, "A": a2, "Bm": a3, "Cm": a3, "y_part": a4, "last_state": a3, "h_ckpt": a4},
        )
        wp.overload(scan_finish, {"y_part": a4, "u": a3, "D": a1, "z": a3, "y_pre": a3, "y": a3})


_declare_overloads()
