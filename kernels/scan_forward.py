"""Warp kernels of the selective-scan forward pass (float32 and float64, CPU and CUDA).

Recurrence, per lane ``(b, d, n)`` (batch, channel, state), with ``h[-1] = 0``::

    h[t] = exp(dt[t] * A[d, n]) * h[t-1] + dt[t] * B[b, n, t] * u[t]
    y[t] = sum_n C[b, n, t] * h[t]  (+ D[d] * u[t]) (* silu(z[t]))

Layouts (all C-contiguous) are **time-major** inside the kernels: ``u, dt, z, y: (batch, L, dim)``;
``A: (dim, N)``; ``B, C: (batch, N, L)``; chunk arrays ``(batch, n_chunks, N, dim)``.  Every kernel
makes ``d`` its fastest thread index, so at each step a warp reads/writes 32 consecutive channels
(one 128-byte line) of ``u``/``dt``/``y`` and the chunk arrays, and its ``B``/``C`` loads are one
broadcast.  (A (batch, dim, L) layout with ``d`` fastest makes every thread walk its own row:
measured 2-10x slower on an H100.)

Parallel layout:

* :data:`scan_output` gives each thread one ``(b, state group, chunk, d)``: ``STATE_GROUP``
  states live in registers (unrolled loop), their ``C . h`` sum is formed in-thread, and the
  groups of one channel are summed by :data:`scan_finish` from a ``(n_groups, batch, L, dim)``
  buffer (deterministic, no atomics).
* Time parallelism (long ``L``): :data:`chunk_carry_forward` computes, per lane and time chunk,
  the chunk's affine map ``h_end = a * h_start + b`` (``a = exp(A * sum(dt))``, a product of
  numbers in (0, 1] for ``A <= 0``: never divided by); :data:`chunk_combine` composes those
  maps sequentially over the (few) chunks, giving each chunk's start state; the output kernel
  then runs every chunk concurrently from its start state.  With one chunk the scan is a single
  pass per lane group and the carry kernels are skipped.
"""

from __future__ import annotations

from typing import Any

import warp as wp

__all__ = [
    "STATE_GROUP",
    "WINDOW",
    "delta_prepare",
    "chunk_carry_forward",
    "chunk_combine",
    "scan_output",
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
def chunk_carry_forward(
    u: wp.array3d(dtype=Any),  # (B, L, D)
    dt: wp.array3d(dtype=Any),  # (B, L, D)
    A: wp.array2d(dtype=Any),  # (D, N)
    Bm: wp.array3d(dtype=Any),  # (B, N, L)
    chunk_len: int,
    carry_a: wp.array4d(dtype=Any),  # (B, nC, N, D) out: prod_t exp(dt A)
    carry_b: wp.array4d(dtype=Any),  # (B, nC, N, D) out: chunk end state from h = 0
):
    """Per lane and chunk, the chunk's affine map ``h_end = carry_a * h_start + carry_b``."""
    b, c, n, d = wp.tid()
    L = u.shape[1]
    t0 = c * chunk_len
    t1 = wp.min(t0 + chunk_len, L)
    a_n = A[d, n]
    h = u.dtype(0.0)
    dt_sum = u.dtype(0.0)
    for t in range(t0, t1):
        dtv = dt[b, t, d]
        h = wp.exp(dtv * a_n) * h + dtv * Bm[b, n, t] * u[b, t, d]
        dt_sum += dtv
    carry_a[b, c, n, d] = wp.exp(a_n * dt_sum)
    carry_b[b, c, n, d] = h


@wp.kernel
def chunk_combine(
    carry_a: wp.array4d(dtype=Any),  # (B, nC, N, D)
    carry_b: wp.array4d(dtype=Any),  # (B, nC, N, D) in: local ends; out: chunk start states
    forward: int,
    carry_r: wp.array4d(dtype=Any),  # (B, nC, N, D) in: local reverse adjoints; out: incoming adjoints
    reverse: int,
    q_end: wp.array3d(dtype=Any),  # (B, D, N) adjoint entering from beyond the last step, or empty
    has_q_end: int,
):
    """Sequential composition of the per-chunk affine maps of one lane, in place.

    forward: ``start[0] = 0``, ``start[c+1] = a[c] * start[c] + b[c]``.
    reverse (adjoints): ``q_in[nC-1] = q_end``, ``q_in[c-1] = a[c] * q_in[c] + r[c]``, where
    ``q_in[c]`` is the adjoint flowing into chunk ``c`` from its future.
    """
    b, n, d = wp.tid()
    n_chunks = carry_a.shape[1]
    if forward != 0:
        h = carry_a.dtype(0.0)
        for c in range(n_chunks):
            local = carry_b[b, c, n, d]
            carry_b[b, c, n, d] = h
            h = carry_a[b, c, n, d] * h + local
    if reverse != 0:
        q = carry_a.dtype(0.0)
        if has_q_end != 0:
            q = q_end[b, d, n]
        for i in range(n_chunks):
            c = n_chunks - 1 - i
            local = carry_r[b, c, n, d]
            carry_r[b, c, n, d] = q
            q = carry_a[b, c, n, d] * q + local


@wp.kernel
def scan_output(
    u: wp.array3d(dtype=Any),  # (B, L, D)
    dt: wp.array3d(dtype=Any),  # (B, L, D)
    A: wp.array2d(dtype=Any),  # (D, N)
    Bm: wp.array3d(dtype=Any),  # (B, N, L)
    Cm: wp.array3d(dtype=Any),  # (B, N, L)
    chunk_len: int,
    start: wp.array4d(dtype=Any),  # (B, nC, N, D) chunk start states (unused when has_start == 0)
    has_start: int,
    y_part: wp.array4d(dtype=Any),  # (nG, B, L, D) out: sum over the group's states of C h
    last_state: wp.array3d(dtype=Any),  # (B, D, N) out when want_last != 0
    want_last: int,
    h_ckpt: wp.array4d(dtype=Any),  # (B, nW, N, D) out when want_ckpt != 0: state before each window
    want_ckpt: int,
):
    """One thread per (b, group of STATE_GROUP states, chunk, d); states in registers.

    ``d`` is the fastest thread index: the threads of a warp share (b, n, t), so every load of
    ``B``/``C`` is one broadcast and ``u``/``dt``/``y_part`` accesses are 32 consecutive floats.
    """
    b, g, c, d = wp.tid()
    L = u.shape[1]
    N = A.shape[1]
    n_chunks = (L + chunk_len - 1) // chunk_len
    t0 = c * chunk_len
    t1 = wp.min(t0 + chunk_len, L)
    n0 = g * STATE_GROUP
    h = wp.vector(dtype=u.dtype, length=STATE_GROUP)
    a = wp.vector(dtype=u.dtype, length=STATE_GROUP)
    for k in range(STATE_GROUP):
        n = n0 + k
        if n < N:
            a[k] = A[d, n]
            if has_start != 0:
                h[k] = start[b, c, n, d]
    for t in range(t0, t1):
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
    if want_last != 0 and c == n_chunks - 1:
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
    y_pre: wp.array3d(dtype=Any),  # (B, L, D) out (before gating; used by the backward) when has_z
    y: wp.array3d(dtype=Any),  # (B, L, D) out
):
    """``y = (sum_g y_part[g] + D u) * silu(z)``."""
    b, t, d = wp.tid()
    s = u.dtype(0.0)
    for g in range(y_part.shape[0]):
        s += y_part[g, b, t, d]
    if has_D != 0:
        s += D[d] * u[b, t, d]
    if has_z != 0:
        y_pre[b, t, d] = s
        zv = z[b, t, d]
        s = s * zv * sigmoid(zv)
    y[b, t, d] = s


def _declare_overloads() -> None:
    """Declare both float overloads up front so each module compiles once per device."""
    for scalar in (wp.float32, wp.float64):
        a1, a2, a3, a4 = (wp.array(dtype=scalar), wp.array2d(dtype=scalar), wp.array3d(dtype=scalar), wp.array4d(dtype=scalar))
        wp.overload(delta_prepare, {"delta": a3, "delta_bias": a1, "dt": a3})
        wp.overload(chunk_carry_forward, {"u": a3, "dt": a3, "A": a2, "Bm": a3, "carry_a": a4, "carry_b": a4})
        wp.overload(chunk_combine, {"carry_a": a4, "carry_b": a4, "carry_r": a4, "q_end": a3})
        wp.overload(
            scan_output,
            {"u": a3, "dt": a3, "A": a2, "Bm": a3, "Cm": a3, "start": a4, "y_part": a4, "last_state": a3, "h_ckpt": a4},
        )
        wp.overload(scan_finish, {"y_part": a4, "u": a3, "D": a1, "z": a3, "y_pre": a3, "y": a3})


_declare_overloads()
