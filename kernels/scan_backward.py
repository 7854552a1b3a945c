"""Warp kernels of the selective-scan backward pass (hand-written adjoint, float32 and float64).

With ``g[t] = dL/dy_pre[t]`` (``dy * silu(z)``), the adjoint of the state is the reverse scan::

    dh[t] = g[t] * C[n, t] + q[t+1],     q[t] = a[t] * dh[t],     a[t] = exp(dt[t] * A[n])

(``q[L]`` is the gradient arriving through ``last_state``, else 0), and per step::

    du[t]  += dh[t] * dt[t] * B[n, t]                 (sum over n)
    ddt[t] += dh[t] * (B[n, t] u[t] + A[n] a[t] h[t-1])   (sum over n)
    dA[n]  += dh[t] * dt[t] * a[t] * h[t-1]             (sum over b, t)
    dB[n, t] += dh[t] * dt[t] * u[t]                  (sum over d)
    dC[n, t] += g[t] * h[t]                           (sum over d)

Memory: recompute, not store.  Storing every ``h[t]`` would take ``batch*dim*N*L`` values (4 GB
in float32 at EgoFlow's (32, 1536, 256, 80)); instead the state and its adjoint are checkpointed
every ``WINDOW`` steps (1/16 of that; three such arrays live during the backward). The state
checkpoints are saved by the forward when given ``h_ckpt`` (else recomputed), the adjoint ones are
found by the same chunked scan as the forward (:data:`window_carries` +
:data:`~.scan_forward.chunk_combine`, parallel over time), and each window's 16 steps are
recomputed in registers.  Two reduction kernels then walk the windows:
:data:`reduce_over_states` (one thread per (b, window, d), loop over n: du, ddelta, dA, dD,
ddelta_bias) and :data:`reduce_over_channels` (one thread per (b, window, n, channel slice),
loop over the slice's channels: dB, dC), so the large sums are formed in registers, not with one
atomic per term.  Only dA, dD and ddelta_bias (``batch * n_windows`` terms each) use atomics.
No step divides by a product of decays, so ``exp(dt * A)`` underflowing to 0 is harmless.

Layouts as in :mod:`.scan_forward`: time-major ``(batch, L, dim)`` sequences, checkpoints
``(batch, n_windows, N, dim)``, ``d`` the fastest thread index wherever a kernel walks channels
in parallel.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .scan_forward import STATE_GROUP, WINDOW, sigmoid, step_grad

__all__ = ["WINDOW", "backward_prepare", "window_carries", "reduce_over_states", "reduce_over_channels", "sum_parts"]

# explicit adjoint kernels below: Warp's generated adjoints are never used, so don't build them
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
        s = sigmoid(zv)
        dz[b, t, d] = gy * y_pre[b, t, d] * s * (dy.dtype(1.0) + zv * (dy.dtype(1.0) - s))
        gy = gy * zv * s
    g[b, t, d] = gy


@wp.kernel
def window_carries(
    u: wp.array3d(dtype=Any),  # (B, L, D)
    dt: wp.array3d(dtype=Any),  # (B, L, D)
    A: wp.array2d(dtype=Any),  # (D, N)
    Bm: wp.array3d(dtype=Any),  # (B, N, L)
    Cm: wp.array3d(dtype=Any),  # (B, N, L)
    g: wp.array3d(dtype=Any),  # (B, L, D)
    carry_a: wp.array4d(dtype=Any),  # (B, nW, N, D) out: prod exp(dt A) over the window
    carry_h: wp.array4d(dtype=Any),  # (B, nW, N, D) out: end state from h = 0
    carry_q: wp.array4d(dtype=Any),  # (B, nW, N, D) out: q at the window start from q = 0 at its end
    do_h: int,  # 0: the forward saved the window start states; skip the state sweep (carry_h unused)
    do_q: int,  # 0: skip the adjoint sweep (carry_q unused)
):
    """Both affine maps of one window (state forward, adjoint backward) for STATE_GROUP states.

    One thread per (b, state group, window, d), ``d`` fastest (``B``/``C`` loads are warp
    broadcasts); the group's states, adjoints and decay rates live in registers.  The decays are
    evaluated twice (forward and reverse sweep) rather than kept: 16 x 16 values would not fit.
    """
    b, grp, j, d = wp.tid()
    L = u.shape[1]
    N = A.shape[1]
    t0 = j * WINDOW
    t1 = wp.min(t0 + WINDOW, L)
    n0 = grp * STATE_GROUP
    a = wp.vector(dtype=u.dtype, length=STATE_GROUP)
    h = wp.vector(dtype=u.dtype, length=STATE_GROUP)
    q = wp.vector(dtype=u.dtype, length=STATE_GROUP)
    for k in range(STATE_GROUP):
        if n0 + k < N:
            a[k] = A[d, n0 + k]
    dt_sum = u.dtype(0.0)
    for t in range(t0, t1):
        dtv = dt[b, t, d]
        dt_sum += dtv
        if do_h != 0:
            du = dtv * u[b, t, d]
            for k in range(STATE_GROUP):
                n = n0 + k
                if n < N:
                    h[k] = wp.exp(dtv * a[k]) * h[k] + du * Bm[b, n, t]
    for i in range(t1 - t0):
        if do_q == 0:
            break
        t = t1 - 1 - i
        dtv = dt[b, t, d]
        gv = g[b, t, d]
        for k in range(STATE_GROUP):
            n = n0 + k
            if n < N:
                q[k] = wp.exp(dtv * a[k]) * (gv * Cm[b, n, t] + q[k])
    for k in range(STATE_GROUP):
        n = n0 + k
        if n < N:
            carry_a[b, j, n, d] = wp.exp(a[k] * dt_sum)
            if do_h != 0:
                carry_h[b, j, n, d] = h[k]
            if do_q != 0:
                carry_q[b, j, n, d] = q[k]


@wp.kernel
def reduce_over_states(
    u: wp.array3d(dtype=Any),  # (B, L, D)
    delta: wp.array3d(dtype=Any),  # (B, L, D) raw delta (for the softplus derivative)
    dt: wp.array3d(dtype=Any),  # (B, L, D) effective step
    A: wp.array2d(dtype=Any),  # (D, N), or (N, D) when a_transposed
    a_transposed: int,
    Bm: wp.array3d(dtype=Any),  # (B, N, L)
    Cm: wp.array3d(dtype=Any),  # (B, N, L)
    D: wp.array(dtype=Any),  # (D,) or empty
    has_D: int,
    delta_bias: wp.array(dtype=Any),  # (D,) or empty
    has_bias: int,
    use_softplus: int,
    g: wp.array3d(dtype=Any),  # (B, L, D)
    h_start: wp.array4d(dtype=Any),  # (B, nW, N, D) state before each window
    q_in: wp.array4d(dtype=Any),  # (B, nW, N, D) adjoint entering each window from its end
    du: wp.array3d(dtype=Any),  # (B, L, D) out
    ddelta: wp.array3d(dtype=Any),  # (B, L, D) out
    dA: wp.array2d(dtype=Any),  # (D, N), or (N, D) when a_transposed; accumulated (zeroed by the caller)
    dD: wp.array(dtype=Any),  # (D,) accumulated when has_D
    dbias: wp.array(dtype=Any),  # (D,) accumulated when has_bias
):
    """One thread per (b, window, d): loop over the states, sums over n in registers.

    ``d`` is the fastest thread index so that the ``B``/``C`` loads of a warp are broadcasts.
    With ``a_transposed`` ``A`` and ``dA`` are state-major ``(N, D)``, so that a warp's reads
    of ``A`` and atomic adds to ``dA`` for one ``n`` touch 32 consecutive channels (one line)
    instead of 32 lines ``N`` apart.
    """
    b, j, d = wp.tid()
    L = u.shape[1]
    N = Bm.shape[1]
    t0 = j * WINDOW
    zero = u.dtype(0.0)
    dtv = wp.vector(dtype=u.dtype, length=WINDOW)
    uv = wp.vector(dtype=u.dtype, length=WINDOW)
    gv = wp.vector(dtype=u.dtype, length=WINDOW)
    du_acc = wp.vector(dtype=u.dtype, length=WINDOW)
    ddt_acc = wp.vector(dtype=u.dtype, length=WINDOW)
    av = wp.vector(dtype=u.dtype, length=WINDOW)
    hp = wp.vector(dtype=u.dtype, length=WINDOW)
    for k in range(WINDOW):
        t = t0 + k
        if t < L:
            dtv[k] = dt[b, t, d]
            uv[k] = u[b, t, d]
            gv[k] = g[b, t, d]
    for n in range(N):
        a_n = zero
        if a_transposed != 0:
            a_n = A[n, d]
        else:
            a_n = A[d, n]
        h = h_start[b, j, n, d]
        for k in range(WINDOW):
            t = t0 + k
            if t < L:
                a_t = wp.exp(dtv[k] * a_n)
                av[k] = a_t
                hp[k] = h
                h = a_t * h + dtv[k] * uv[k] * Bm[b, n, t]
        q = q_in[b, j, n, d]
        dA_acc = zero
        for i in range(WINDOW):
            k = WINDOW - 1 - i
            t = t0 + k
            if t < L:
                dh = gv[k] * Cm[b, n, t] + q
                bv = Bm[b, n, t]
                x = dh * av[k] * hp[k]
                du_acc[k] = du_acc[k] + dh * dtv[k] * bv
                ddt_acc[k] = ddt_acc[k] + dh * bv * uv[k] + a_n * x
                dA_acc += dtv[k] * x
                q = av[k] * dh
        if a_transposed != 0:
            wp.atomic_add(dA, n, d, dA_acc)
        else:
            wp.atomic_add(dA, d, n, dA_acc)
    dD_acc = zero
    dbias_acc = zero
    for k in range(WINDOW):
        t = t0 + k
        if t < L:
            du_t = du_acc[k]
            if has_D != 0:
                du_t += D[d] * gv[k]
                dD_acc += gv[k] * uv[k]
            ddt = step_grad(ddt_acc[k], delta, delta_bias, has_bias, use_softplus, b, t, d)
            du[b, t, d] = du_t
            ddelta[b, t, d] = ddt
            dbias_acc += ddt
    if has_D != 0:
        wp.atomic_add(dD, d, dD_acc)
    if has_bias != 0:
        wp.atomic_add(dbias, d, dbias_acc)


@wp.kernel
def reduce_over_channels(
    u: wp.array3d(dtype=Any),  # (B, L, D)
    dt: wp.array3d(dtype=Any),  # (B, L, D)
    A: wp.array2d(dtype=Any),  # (D, N), or (N, D) when a_transposed (consecutive channels: one line)
    a_transposed: int,
    Bm: wp.array3d(dtype=Any),  # (B, N, L)
    Cm: wp.array3d(dtype=Any),  # (B, N, L)
    g: wp.array3d(dtype=Any),  # (B, L, D)
    h_start: wp.array4d(dtype=Any),  # (B, nW, N, D)
    q_in: wp.array4d(dtype=Any),  # (B, nW, N, D)
    dB: wp.array4d(dtype=Any),  # (B, N, L, P) out: partial sums over channel slice p
    dC: wp.array4d(dtype=Any),  # (B, N, L, P) out
):
    """One thread per (b, window, n, channel slice p): loop over the slice's channels.

    Slice ``p`` holds the channels ``d = p, p + P, p + 2P, ...``, and ``p`` is the fastest thread
    index, so at every step the threads of a warp read 32 consecutive channels of ``u``/``dt``/
    ``g`` and of the checkpoints (one line each), while ``B``/``C`` are per-warp broadcasts.  The
    P partial sums are added in a fixed order by :data:`sum_parts` (deterministic).
    """
    b, j, n, p = wp.tid()
    L = u.shape[1]
    n_dim = u.shape[2]
    n_parts = dB.shape[3]
    t0 = j * WINDOW
    cv = wp.vector(dtype=u.dtype, length=WINDOW)
    dB_acc = wp.vector(dtype=u.dtype, length=WINDOW)
    dC_acc = wp.vector(dtype=u.dtype, length=WINDOW)
    av = wp.vector(dtype=u.dtype, length=WINDOW)
    hv = wp.vector(dtype=u.dtype, length=WINDOW)
    dtu = wp.vector(dtype=u.dtype, length=WINDOW)
    gv = wp.vector(dtype=u.dtype, length=WINDOW)
    bv = wp.vector(dtype=u.dtype, length=WINDOW)
    for k in range(WINDOW):
        t = t0 + k
        if t < L:
            cv[k] = Cm[b, n, t]
            bv[k] = Bm[b, n, t]
    for d in range(p, n_dim, n_parts):
        a_n = u.dtype(0.0)
        if a_transposed != 0:
            a_n = A[n, d]
        else:
            a_n = A[d, n]
        h = h_start[b, j, n, d]
        for k in range(WINDOW):
            t = t0 + k
            if t < L:
                dtv = dt[b, t, d]
                a_t = wp.exp(dtv * a_n)
                x = dtv * u[b, t, d]
                h = a_t * h + x * bv[k]
                av[k] = a_t
                hv[k] = h
                dtu[k] = x
                gv[k] = g[b, t, d]
        q = q_in[b, j, n, d]
        for i in range(WINDOW):
            k = WINDOW - 1 - i
            t = t0 + k
            if t < L:
                dh = gv[k] * cv[k] + q
                dC_acc[k] = dC_acc[k] + gv[k] * hv[k]
                dB_acc[k] = dB_acc[k] + dh * dtu[k]
                q = av[k] * dh
    for k in range(WINDOW):
        t = t0 + k
        if t < L:
            dB[b, n, t, p] = dB_acc[k]
            dC[b, n, t, p] = dC_acc[k]


@wp.kernel
def sum_parts(
    dB_part: wp.array4d(dtype=Any),  # (B, N, L, P)
    dC_part: wp.array4d(dtype=Any),  # (B, N, L, P)
    dB: wp.array3d(dtype=Any),  # (B, N, L) out
    dC: wp.array3d(dtype=Any),  # (B, N, L) out
):
    """Sum the per-slice partial dB, dC over the slices (fixed order: deterministic)."""
    b, n, t = wp.tid()
    sb = dB.dtype(0.0)
    sc = dB.dtype(0.0)
    for p in range(dB_part.shape[3]):
        sb += dB_part[b, n, t, p]
        sc += dC_part[b, n, t, p]
    dB[b, n, t] = sb
    dC[b, n, t] = sc


def _declare_overloads() -> None:
    """Declare both float overloads up front so the module compiles once per device."""
    for scalar in (wp.float32, wp.float64):
        a1, a2, a3, a4 = (wp.array(dtype=scalar), wp.array2d(dtype=scalar), wp.array3d(dtype=scalar), wp.array4d(dtype=scalar))
        wp.overload(backward_prepare, {"dy": a3, "z": a3, "y_pre": a3, "g": a3, "dz": a3})
        wp.overload(window_carries, {"u": a3, "dt": a3, "A": a2, "Bm": a3, "Cm": a3, "g": a3, "carry_a": a4, "carry_h": a4, "carry_q": a4})
        wp.overload(
            reduce_over_states,
            {"u": a3, "delta": a3, "dt": a3, "A": a2, "Bm": a3, "Cm": a3, "D": a1, "delta_bias": a1, "g": a3,
             "h_start": a4, "q_in": a4, "du": a3, "ddelta": a3, "dA": a2, "dD": a1, "dbias": a1},
        )
        wp.overload(
            reduce_over_channels,
            {"u": a3, "dt": a3, "A": a2, "Bm": a3, "Cm": a3, "g": a3, "h_start": a4, "q_in": a4, "dB": a4, "dC": a4},
        )
        wp.overload(sum_parts, {"dB_part": a4, "dC_part": a4, "dB": a3, "dC": a3})


_declare_overloads()
