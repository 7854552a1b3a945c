"""The selective-scan backward as one reverse sweep per lane group (the CPU schedule; hand-written adjoint).

With ``g[t] = dL/dy_pre[t]`` (``dy * silu(z)``), the adjoint of the state is the reverse scan::

    dh[t] = g[t] * C[n, t] + q[t+1],     q[t] = a[t] * dh[t],     a[t] = exp(dt[t] * A[n])

(``q[L]`` is the gradient arriving through ``last_state``, else 0), and per step::

    du[t]  += dh[t] * dt[t] * B[n, t]                 (sum over n)
    ddt[t] += dh[t] * (B[n, t] u[t] + A[n] a[t] h[t-1])   (sum over n)
    dA[n]  += dh[t] * dt[t] * a[t] * h[t-1]             (sum over b, t)
    dB[n, t] += dh[t] * dt[t] * u[t]                  (sum over d)
    dC[n, t] += g[t] * h[t]                           (sum over d)

No step divides by a product of decays, so ``exp(dt * A)`` underflowing to 0 is harmless.

Schedule.  Warp runs a CPU launch on one thread, so time parallelism buys nothing there and every
recomputation costs in full; this schedule evaluates each ``exp(dt * A)`` once:

* :data:`backward_prepare` undoes the gate: ``g = dy * silu(z)`` and ``dz``;
* :data:`lane_backward`, one thread per ``(b, state group, d)``, walks the windows from the last
  to the first, carrying the adjoint ``q`` of its ``STATE_GROUP`` states.  Per window it replays
  the window's ``WINDOW`` steps from the state the forward saved there (``h_ckpt``), keeping the
  decays and previous states in a ``WINDOW x STATE_GROUP`` local matrix, then runs the reverse
  steps.  ``du``/``ddelta`` (sums over n) and ``dB``/``dC`` (sums over d) are accumulated with
  ``wp.atomic_add``, ``dA`` in registers (one add per lane at the end);
* :data:`lane_backward_finish`, one thread per ``(b, d)``: the ``D`` skip term, the softplus
  derivative, ``dD`` and ``ddelta_bias``.

Its atomics into ``dB``/``dC`` are contended by every channel, so on a GPU this schedule is slow;
the GPU one is :mod:`.scan_gpu_backward`.  It needs ``du``, ``ddelta``, ``dB``, ``dC`` and ``dA``
zeroed by the caller.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .scan_forward import STATE_GROUP, WINDOW, gate_slope, sigmoid, step_grad

__all__ = ["backward_prepare", "lane_backward", "lane_backward_finish"]

# hand-written adjoint kernels: Warp's generated ones are never used
wp.set_module_options({"enable_backward": False})


@wp.kernel
def backward_prepare(
    dy: wp.array3d(dtype=Any),  # (B, L, D)
    z: wp.array3d(dtype=Any),  # (B, L, D) or empty
    y_pre: wp.array3d(dtype=Any),  # (B, L, D) or empty
    has_z: int,
    g: wp.array3d(dtype=Any),  # (B, L, D) out: dL/dy_pre
    dz: wp.array3d(dtype=Any),  # (B, L, D) out when has_z
):
    """Undo the gate ``y = y_pre * silu(z)``."""
    b, t, d = wp.tid()
    gy = dy[b, t, d]
    if has_z != 0:
        zv = z[b, t, d]
        dz[b, t, d] = gy * gate_slope(zv, y_pre[b, t, d])
        gy = gy * zv * sigmoid(zv)
    g[b, t, d] = gy


@wp.kernel
def lane_backward(
    u: wp.array3d(dtype=Any),  # (B, L, D)
    dt: wp.array3d(dtype=Any),  # (B, L, D) effective step
    A: wp.array2d(dtype=Any),  # (D, N)
    Bm: wp.array3d(dtype=Any),  # (B, N, L)
    Cm: wp.array3d(dtype=Any),  # (B, N, L)
    g: wp.array3d(dtype=Any),  # (B, L, D) dL/dy_pre
    h_ckpt: wp.array4d(dtype=Any),  # (B, nW, N, D) state before each window (saved by the forward)
    q_end: wp.array3d(dtype=Any),  # (B, D, N) dL/d last_state, or empty
    has_q_end: int,
    du: wp.array3d(dtype=Any),  # (B, L, D) accumulated: sum over n of dh dt B
    ddt: wp.array3d(dtype=Any),  # (B, L, D) accumulated: dL/d dt (before the softplus)
    dA: wp.array2d(dtype=Any),  # (D, N) accumulated
    dB: wp.array3d(dtype=Any),  # (B, N, L) accumulated
    dC: wp.array3d(dtype=Any),  # (B, N, L) accumulated
):
    """One thread per (b, state group, d): the reverse sweep over all windows."""
    b, grp, d = wp.tid()
    L = u.shape[1]
    N = A.shape[1]
    n0 = grp * STATE_GROUP
    n_win = (L + WINDOW - 1) // WINDOW
    zero = u.dtype(0.0)
    a = wp.vector(dtype=u.dtype, length=STATE_GROUP)
    q = wp.vector(dtype=u.dtype, length=STATE_GROUP)
    dA_acc = wp.vector(dtype=u.dtype, length=STATE_GROUP)
    h = wp.vector(dtype=u.dtype, length=STATE_GROUP)
    decay = wp.matrix(dtype=u.dtype, shape=(WINDOW, STATE_GROUP))
    h_prev = wp.matrix(dtype=u.dtype, shape=(WINDOW, STATE_GROUP))
    for k in range(STATE_GROUP):
        if n0 + k < N:
            a[k] = A[d, n0 + k]
            if has_q_end != 0:
                q[k] = q_end[b, d, n0 + k]
    for wi in range(n_win):
        w = n_win - 1 - wi
        t0 = w * WINDOW
        steps = wp.min(WINDOW, L - t0)
        for k in range(STATE_GROUP):
            if n0 + k < N:
                h[k] = h_ckpt[b, w, n0 + k, d]
        for i in range(steps):
            t = t0 + i
            dtv = dt[b, t, d]
            x = dtv * u[b, t, d]
            for k in range(STATE_GROUP):
                n = n0 + k
                if n < N:
                    e = wp.exp(dtv * a[k])
                    decay[i, k] = e
                    h_prev[i, k] = h[k]
                    h[k] = e * h[k] + x * Bm[b, n, t]
        for ii in range(steps):
            i = steps - 1 - ii
            t = t0 + i
            dtv = dt[b, t, d]
            uv = u[b, t, d]
            gv = g[b, t, d]
            du_sum = zero
            ddt_sum = zero
            for k in range(STATE_GROUP):
                n = n0 + k
                if n < N:
                    bv = Bm[b, n, t]
                    e = decay[i, k]
                    hp = h_prev[i, k]
                    dh = gv * Cm[b, n, t] + q[k]
                    xa = dh * e * hp
                    du_sum += dh * dtv * bv
                    ddt_sum += dh * bv * uv + a[k] * xa
                    dA_acc[k] = dA_acc[k] + dtv * xa
                    wp.atomic_add(dB, b, n, t, dh * dtv * uv)
                    wp.atomic_add(dC, b, n, t, gv * (e * hp + dtv * uv * bv))
                    q[k] = e * dh
            wp.atomic_add(du, b, t, d, du_sum)
            wp.atomic_add(ddt, b, t, d, ddt_sum)
    for k in range(STATE_GROUP):
        if n0 + k < N:
            wp.atomic_add(dA, d, n0 + k, dA_acc[k])


@wp.kernel
def lane_backward_finish(
    u: wp.array3d(dtype=Any),  # (B, L, D)
    delta: wp.array3d(dtype=Any),  # (B, L, D) raw delta
    g: wp.array3d(dtype=Any),  # (B, L, D)
    D: wp.array(dtype=Any),  # (D,) or empty
    has_D: int,
    delta_bias: wp.array(dtype=Any),  # (D,) or empty
    has_bias: int,
    use_softplus: int,
    du: wp.array3d(dtype=Any),  # (B, L, D) in/out: + D g
    ddelta: wp.array3d(dtype=Any),  # (B, L, D) in: dL/d dt; out: dL/d delta
    dD: wp.array(dtype=Any),  # (D,) accumulated when has_D
    dbias: wp.array(dtype=Any),  # (D,) accumulated when has_bias
):
    """One thread per (b, d): the terms outside the recurrence (skip, softplus, bias)."""
    b, d = wp.tid()
    L = u.shape[1]
    dD_acc = u.dtype(0.0)
    dbias_acc = u.dtype(0.0)
    for t in range(L):
        gv = g[b, t, d]
        if has_D != 0:
            du[b, t, d] = du[b, t, d] + D[d] * gv
            dD_acc += gv * u[b, t, d]
        v = step_grad(ddelta[b, t, d], delta, delta_bias, has_bias, use_softplus, b, t, d)
        ddelta[b, t, d] = v
        dbias_acc += v
    if has_D != 0:
        wp.atomic_add(dD, d, dD_acc)
    if has_bias != 0:
        wp.atomic_add(dbias, d, dbias_acc)


def _declare_overloads() -> None:
    """Both float overloads up front so the module compiles once per device."""
    for scalar in (wp.float32, wp.float64):
        a1, a2, a3, a4 = (wp.array(dtype=scalar), wp.array2d(dtype=scalar), wp.array3d(dtype=scalar), wp.array4d(dtype=scalar))
        wp.overload(backward_prepare, {"dy": a3, "z": a3, "y_pre": a3, "g": a3, "dz": a3})
        wp.overload(
            lane_backward,
            {"u": a3, "dt": a3, "A": a2, "Bm": a3, "Cm": a3, "g": a3, "h_ckpt": a4, "q_end": a3,
             "du": a3, "ddt": a3, "dA": a2, "dB": a3, "dC": a3},
        )
        wp.overload(
            lane_backward_finish,
            {"u": a3, "delta": a3, "g": a3, "D": a1, "delta_bias": a1, "du": a3, "ddelta": a3, "dD": a1, "dbias": a1},
        )


_declare_overloads()
