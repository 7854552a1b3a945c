"""The GPU backward of the selective scan (``"tiled"``): the layout of :mod:`.scan_gpu`, run in reverse.

Same adjoint as :mod:`.scan_backward` (the formulas are there).  Launched like the tiled forward:
``wp.launch_tiled(dim=(batch, ceil(dim / 32), state_blocks), block_dim=32 * groups)``, thread
``(g, c)`` owning the :data:`~.scan_gpu.STATES` states ``n0 + k`` of channel ``d0 + c``.

The thread walks the sequence backwards one ``WINDOW`` (16 steps) at a time.  Per window:

* **staging, two phases** (block barriers between them): A, every input is read along its
  contiguous axis (:func:`~.scan_gpu.staged_element`) into shared memory - ``delta + bias`` and
  ``dt`` (0 past ``L`` and past the last channel, so those lanes add nothing to ``dB``/``dC``), ``u``,
  ``dy``, ``z``, and the ``B``/``C`` rows; the loads are independent of each other (one memory latency
  a window, hidden by the block's other warps and the SM's second block); B, the warp that owns a
  step computes ``dt u`` and ``g = dy silu(z)`` (and stores ``dz``) from those rows;
* **replay**: from the forward's checkpoint ``h_ckpt`` each thread advances its states through the
  window keeping the state before each :data:`PIECE` of 4 steps, then takes the pieces from last to
  first: it replays the piece keeping every state and ``exp(dt A)`` in registers and runs its reverse
  steps, the adjoint ``q`` of its states carried in registers across the whole sequence (``exp`` is
  evaluated 1.75 times per state-step);
* **sums over the states** (``du``, ``ddelta``): per thread over its states into per-warp shared rows;
  after a barrier the warp that owns a step sums its row over the warps and finishes it (``dt``,
  ``D``, softplus derivative) when one state block holds every state, else writes partial sums that
  :data:`finish_state_blocks` adds up and finishes in one pass;
* **sums over the channels** (``dB[n, t] = sum_d dh dt u``, ``dC[n, t] = sum_d g h``): after each piece
  a thread writes its 4 ``dh`` and 4 ``h`` of each step into a per-warp shared buffer (rows padded to
  :data:`SUM_STRIDE` = 36 so that the 8 lanes of a quarter-warp hit distinct banks), ``__syncwarp``,
  and lane ``c`` computes one of the piece's 32 sums as a dot product of its row with the step's row
  of ``dt u`` or ``g`` (:func:`row_dot`: 16 128-bit shared loads and 32 FMAs); one partial per
  32-channel tile is stored and :data:`sum_channel_tiles` adds the tiles in a fixed order
  (deterministic, no atomics).  This replaces a transposing butterfly of 9 warp shuffles, 9 adds and
  14 selects per step and thread (8 instructions per state-step -> ~4.5);
* **over batch and time** (``dA``): in registers over time, one partial per batch element, summed by
  :data:`sum_batch`.  ``dD`` and ``ddelta_bias``: per-thread sums over its rows, one atomic add each.

Shared memory is written with :func:`~.scan_gpu.shared_put` (no block barrier per element store,
unlike Warp's ``tile[i] = v``, which put ~44 barriers in each window of the previous version); four
barriers a window.  On CPU the kernel runs as Warp's cooperative fibers (slowly, for testing);
:func:`warp_sync` is a block barrier there.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .scan_forward import WINDOW, sigmoid
from .scan_gpu import (
    CHANNELS,
    LOG2E,
    MAX_ROWS,
    MAX_WARPS,
    STATE_ROWS,
    STATES,
    block_sync,
    exp2,
    load_or_zero,
    sequence_or_zero,
    shared_get4,
    shared_put,
    staged_element,
    staged_row,
    step_size,
    thread_layout,
)

__all__ = ["BACKWARD_SHARED_ELEMENTS", "LN2", "finish_state_blocks", "row_dot", "sum_batch", "sum_channel_tiles", "tiled_backward", "warp_sync"]

wp.set_module_options({"enable_backward": False})

#: steps per piece of a window: the piece is replayed, keeping every ``h[t-1]`` and ``exp(dt A)``
PIECE = wp.constant(4)
#: pieces per window
PIECES = wp.constant(int(WINDOW) // int(PIECE))
#: values a thread keeps for one piece's reverse steps: exp(dt A) of each step, and the states
REPLAY = wp.constant(int(PIECE) * int(STATES))
REPLAY_STATES = wp.constant((int(PIECE) + 1) * int(STATES))
#: the channel-sum buffer of a warp: a piece's dB and dC terms, row ``step * 8 + value`` (4 dB terms,
#: then 4 dC terms), one column per lane, rows padded to SUM_STRIDE (a multiple of 4 for 128-bit loads;
#: 36 makes the 8 lanes of each quarter-warp read distinct banks)
SUM_STRIDE = wp.constant(36)
SUM_ROWS = wp.constant(int(PIECE) * 8)
SUM_BUFFER = wp.constant(int(MAX_WARPS) * int(PIECE) * 8 * int(SUM_STRIDE))
#: flat sizes of the shared buffers: [step, channel] and [warp, step, channel] over a window
WINDOW_CHANNELS = wp.constant(int(WINDOW) * int(CHANNELS))
WARP_WINDOW_CHANNELS = wp.constant(int(MAX_WARPS) * int(WINDOW) * int(CHANNELS))
#: shared-memory elements per block of :data:`tiled_backward` (the sum of its ``wp.tile_zeros`` buffers, checked
#: against its source by a test): 7 [step, channel] rows, B, C, 2 per-warp sums, the channel-sum buffer;
#: 88 KB in float32, 176 KB in float64 (more than an A100 or an sm_86/89 card gives a block)
BACKWARD_SHARED_ELEMENTS = (7 * int(WINDOW_CHANNELS) + 2 * int(STATE_ROWS) + 2 * int(WARP_WINDOW_CHANNELS)
                            + int(SUM_BUFFER))
# each thread stages two B and two C values a window: a warp's STATES rows x WINDOW steps are 2 x its 32 lanes
assert int(STATES) * int(WINDOW) == 64
#: ``ln 2``: ``sum_n A[n] x = ln2 * sum_n (A[n] log2 e) x``
LN2 = 0.6931471805599453

_ROW_DOT = """
    // sum over the 32 lanes l of x[i + l] * w[j + l]: one row of the channel-sum buffer against one
    // step's row of dt * u (dB rows) or g (dC rows); i and j multiples of 4
    const wp::{T}* w = use_g ? g.data.ptr : du.data.ptr;
#if defined(__CUDA_ARCH__)
    const {vec}* px = reinterpret_cast<const {vec}*>(x.data.ptr + i);  // 128-bit shared loads
    const {vec}* pw = reinterpret_cast<const {vec}*>(w + j);
    wp::{T} s0 = 0, s1 = 0;
    #pragma unroll
    for (int m = 0; m < {nv}; ++m) {{
        const {vec} a = px[m], b = pw[m];
        {body}
    }}
    return s0 + s1;
#else
    wp::{T} s = 0;
    for (int m = 0; m < 32; ++m)
        s += x.data.ptr[i + m] * w[j + m];
    return s;
#endif
"""
_ROW_DOT_F32 = _ROW_DOT.format(T="float32", vec="float4", nv=8,
                               body="s0 = fmaf(a.x, b.x, s0); s1 = fmaf(a.y, b.y, s1); s0 = fmaf(a.z, b.z, s0); s1 = fmaf(a.w, b.w, s1);")
_ROW_DOT_F64 = _ROW_DOT.format(T="float64", vec="double2", nv=16, body="s0 = fma(a.x, b.x, s0); s1 = fma(a.y, b.y, s1);")

_SUMS_F32 = wp.tile(dtype=wp.float32, shape=(int(SUM_BUFFER),))
_SUMS_F64 = wp.tile(dtype=wp.float64, shape=(int(SUM_BUFFER),))
_ROWS_F32 = wp.tile(dtype=wp.float32, shape=(int(WINDOW_CHANNELS),))
_ROWS_F64 = wp.tile(dtype=wp.float64, shape=(int(WINDOW_CHANNELS),))


@wp.func_native(_ROW_DOT_F32)
def row_dot(x: _SUMS_F32, i: int, du: _ROWS_F32, g: _ROWS_F32, j: int, use_g: int) -> wp.float32:
    """``sum_l x[i + l] * w[j + l]`` over the 32 lanes, ``w`` = ``g`` when ``use_g`` else ``du`` (16 128-bit loads)."""
    ...


@wp.func_native(_ROW_DOT_F64)
def row_dot(x: _SUMS_F64, i: int, du: _ROWS_F64, g: _ROWS_F64, j: int, use_g: int) -> wp.float64:  # noqa: F811
    """Float64 overload of :func:`row_dot`."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    __syncwarp();
#else
    WP_TILE_SYNC();  // CPU fibers: the lanes of a warp run in turn; every thread of the block calls this
#endif
""")
def warp_sync():
    """Barrier over the calling warp (on CPU over the block: every thread must call it)."""
    ...


@wp.func
def softplus_slope(x: Any, use_softplus: int):
    """d softplus(x) / dx = sigmoid(x) (1 above 20, like the forward), or 1 without the softplus."""
    if use_softplus == 0 or x > type(x)(20.0):
        return type(x)(1.0)
    return sigmoid(x)


@wp.func
def gate_slope(z: Any, y_pre: Any):
    """d (y_pre * silu(z)) / dz."""
    s = sigmoid(z)
    return y_pre * s * (type(z)(1.0) + z * (type(z)(1.0) - s))


@wp.func
def silu(z: Any):
    return z * sigmoid(z)


@wp.func
def advance(h: Any, a: Any, sdt: Any, sdu: Any, sB: Any, g: int, c: int, r0: int):
    """The states after the ``PIECE`` steps of rows ``r0 ...`` of a window's shared buffers, from ``h``."""
    for i in range(PIECE):
        dtv = sdt[(r0 + i) * CHANNELS + c]
        duv = sdu[(r0 + i) * CHANNELS + c]
        bv = shared_get4(sB, (r0 + i) * MAX_ROWS + g * STATES)
        for k in range(STATES):
            h[k] = exp2(dtv * a[k]) * h[k] + duv * bv[k]
    return h


@wp.kernel(module="unique", enable_backward=False, module_options={"fast_math": True}, cuda_max_registers=128)
def tiled_backward(
    u: wp.array3d(dtype=Any),  # (B, L, D)
    delta: wp.array3d(dtype=Any),  # (B, L, D) raw step
    A: wp.array2d(dtype=Any),  # (D, N)
    Bm: wp.array3d(dtype=Any),  # (B, N, L)
    Cm: wp.array3d(dtype=Any),  # (B, N, L)
    D: wp.array(dtype=Any),  # (D,) or empty (0)
    z: wp.array3d(dtype=Any),  # (B, L, D) or empty
    has_z: int,
    y_pre: wp.array3d(dtype=Any),  # (B, L, D) forward output before the gate (when has_z)
    delta_bias: wp.array(dtype=Any),  # (D,) or empty (0)
    use_softplus: int,
    u_tc: int,  # 1: the array's time axis is contiguous in memory (staged along time; see staged_element)
    delta_tc: int,
    z_tc: int,
    dy_tc: int,
    dy: wp.array3d(dtype=Any),  # (B, L, D) dL/dy
    h_ckpt: wp.array4d(dtype=Any),  # (B, nW, N, D) state before each window (saved by the forward)
    q_end: wp.array3d(dtype=Any),  # (B, D, N) dL/d last_state, or empty
    has_q_end: int,
    direct: int,  # 1: one state block holds every state: finish du/ddelta/dD/dbias here
    du: wp.array3d(dtype=Any),  # (B, L, D) out when direct
    ddelta: wp.array3d(dtype=Any),  # (B, L, D) out when direct
    dz: wp.array3d(dtype=Any),  # (B, L, D) out when has_z and direct (written by state block 0)
    dD: wp.array(dtype=Any),  # (D,) accumulated when direct (zeroed by the caller); empty without D
    dbias: wp.array(dtype=Any),  # (D,) accumulated when direct; empty without delta_bias
    s_part: wp.array4d(dtype=Any),  # (2 * state_blocks, B, L, D) out when not direct: sums over the block's states
    dA_part: wp.array3d(dtype=Any),  # (B, N, D) out: sum over t of dA terms
    dB_part: wp.array4d(dtype=Any),  # (n_dtiles, B, N, L) out: sum over the tile's channels
    dC_part: wp.array4d(dtype=Any),  # (n_dtiles, B, N, L) out
):
    """Reverse sweep of one block: see the module docstring."""
    b, dtile, sblock, lane = wp.tid()
    L = u.shape[1]
    n_dim = u.shape[2]
    N = A.shape[1]
    c, g, d, dc, n0, groups = thread_layout(lane, dtile, sblock, n_dim)
    zero = u.dtype(0.0)
    # the two B/C elements this thread stages each window: state row c // 8 of its warp, steps c % 8 and c % 8 + 8
    kb = c // 8
    ib = c - kb * 8
    nb = n0 + kb
    nbc = wp.min(nb, N - 1)
    a = wp.vector(dtype=u.dtype, length=STATES)  # A * log2(e)
    q = wp.vector(dtype=u.dtype, length=STATES)  # adjoint of h flowing back into the current step
    dA_acc = wp.vector(dtype=u.dtype, length=STATES)
    for k in range(STATES):
        if n0 + k < N:
            a[k] = A[dc, n0 + k] * u.dtype(LOG2E)
            if has_q_end != 0 and d < n_dim:
                q[k] = q_end[b, dc, n0 + k]
    skip = load_or_zero(D, dc)
    d0 = dtile * CHANNELS
    # shared buffers, flat: [step, channel] (dt, dt * u, g = dy * silu(z), u, delta + bias: what the
    # window's steps and its finish read), [step, state row] (B, C: a thread's 4 states are one 128-bit
    # load), [warp, step, channel] (per-warp sums over the states)
    sdt = wp.tile_zeros(shape=(WINDOW_CHANNELS,), dtype=u.dtype, storage="shared")
    sdu = wp.tile_zeros(shape=(WINDOW_CHANNELS,), dtype=u.dtype, storage="shared")
    sg = wp.tile_zeros(shape=(WINDOW_CHANNELS,), dtype=u.dtype, storage="shared")
    su = wp.tile_zeros(shape=(WINDOW_CHANNELS,), dtype=u.dtype, storage="shared")
    sraw = wp.tile_zeros(shape=(WINDOW_CHANNELS,), dtype=u.dtype, storage="shared")
    sdy = wp.tile_zeros(shape=(WINDOW_CHANNELS,), dtype=u.dtype, storage="shared")  # dy and z (with z only)
    sz = wp.tile_zeros(shape=(WINDOW_CHANNELS,), dtype=u.dtype, storage="shared")
    sB = wp.tile_zeros(shape=(STATE_ROWS,), dtype=u.dtype, storage="shared")
    sC = wp.tile_zeros(shape=(STATE_ROWS,), dtype=u.dtype, storage="shared")
    red1 = wp.tile_zeros(shape=(WARP_WINDOW_CHANNELS,), dtype=u.dtype, storage="shared")  # per warp: sum_n dh B
    red2 = wp.tile_zeros(shape=(WARP_WINDOW_CHANNELS,), dtype=u.dtype, storage="shared")  # sum_n (A log2 e) dh e h
    xs = wp.tile_zeros(shape=(SUM_BUFFER,), dtype=u.dtype, storage="shared")  # per warp: a piece's dB / dC terms
    xbase = g * SUM_ROWS * SUM_STRIDE
    dD_acc = zero
    dbias_acc = zero
    # the delta_bias of each staging slot's channel (the slots' channels do not change along the sequence)
    sbias = wp.vector(dtype=u.dtype, length=WINDOW)
    for j in range(WINDOW):
        i, ch = staged_element(j, lane, g, c, groups, WINDOW, delta_tc)
        if i >= 0:
            sbias[j] = load_or_zero(delta_bias, wp.min(d0 + ch, n_dim - 1))
    n_win = (L + WINDOW - 1) // WINDOW
    for wi in range(n_win):
        w = n_win - 1 - wi
        t0 = w * WINDOW
        # stage window w in two phases.  A: each input array is read along its contiguous axis
        # (staged_element) into shared memory: delta + bias and dt (0 past L and past the last channel,
        # so that those lanes add nothing to dB / dC), u, dy (straight into g without z) and z; the loads
        # are independent of each other (one memory latency a window, hidden by the other warps)
        for j in range(WINDOW):
            i, ch = staged_element(j, lane, g, c, groups, WINDOW, delta_tc)
            if i >= 0:
                dch = d0 + ch
                raw = zero
                dtv = zero
                if t0 + i < L and dch < n_dim:
                    raw = delta[b, t0 + i, dch] + sbias[j]
                    dtv = step_size(raw, use_softplus)
                shared_put(sraw, i * CHANNELS + ch, raw)
                shared_put(sdt, i * CHANNELS + ch, dtv)
            i, ch = staged_element(j, lane, g, c, groups, WINDOW, u_tc)
            if i >= 0:
                shared_put(su, i * CHANNELS + ch, sequence_or_zero(u, b, t0 + i, d0 + ch))
            i, ch = staged_element(j, lane, g, c, groups, WINDOW, dy_tc)
            if i >= 0:
                dyv = sequence_or_zero(dy, b, t0 + i, d0 + ch)
                if has_z != 0:
                    shared_put(sdy, i * CHANNELS + ch, dyv)
                else:
                    shared_put(sg, i * CHANNELS + ch, dyv)
            if has_z != 0:
                i, ch = staged_element(j, lane, g, c, groups, WINDOW, z_tc)
                if i >= 0:
                    shared_put(sz, i * CHANNELS + ch, sequence_or_zero(z, b, t0 + i, d0 + ch))
        rb0 = zero
        rb1 = zero
        rc0 = zero
        rc1 = zero
        if nb < N:
            if t0 + ib < L:
                rb0 = Bm[b, nbc, t0 + ib]
                rc0 = Cm[b, nbc, t0 + ib]
            if t0 + ib + 8 < L:
                rb1 = Bm[b, nbc, t0 + ib + 8]
                rc1 = Cm[b, nbc, t0 + ib + 8]
        row = g * STATES + kb
        shared_put(sB, ib * MAX_ROWS + row, rb0)
        shared_put(sB, (ib + 8) * MAX_ROWS + row, rb1)
        shared_put(sC, ib * MAX_ROWS + row, rc0)
        shared_put(sC, (ib + 8) * MAX_ROWS + row, rc1)
        h0 = wp.vector(dtype=u.dtype, length=STATES)
        for k in range(STATES):
            if n0 + k < N:
                h0[k] = h_ckpt[b, w, n0 + k, dc]
        block_sync()
        # B: the rows this warp finishes (channel per lane): dt * u, and g = dy * silu(z) with dz
        for j in range(WINDOW):
            i = staged_row(j, g, groups, WINDOW)
            if i >= 0:
                shared_put(sdu, i * CHANNELS + c, sdt[i * CHANNELS + c] * su[i * CHANNELS + c])
                if has_z != 0:
                    dyv = sdy[i * CHANNELS + c]
                    zv = sz[i * CHANNELS + c]
                    shared_put(sg, i * CHANNELS + c, dyv * silu(zv))
                    if direct != 0 and t0 + i < L and d < n_dim:  # else finish_state_blocks writes dz
                        dz[b, t0 + i, d] = dyv * gate_slope(zv, y_pre[b, t0 + i, d])
        block_sync()
        # the states before each PIECE of the window: the checkpoint, advanced piece by piece
        h1 = advance(h0, a, sdt, sdu, sB, g, c, 0)
        h2 = advance(h1, a, sdt, sdu, sB, g, c, PIECE)
        h3 = advance(h2, a, sdt, sdu, sB, g, c, 2 * PIECE)
        for pp in range(PIECES):  # unrolled: the pieces from last to first
            p = PIECES - 1 - pp
            r0 = p * PIECE
            h = h0
            if p == 1:
                h = h1
            elif p == 2:
                h = h2
            elif p == 3:
                h = h3
            # replay the piece, keeping every state (hs[i] before step i, hs[i + 1] after it) and
            # exp(dt A) in registers
            hs = wp.vector(dtype=u.dtype, length=REPLAY_STATES)
            es = wp.vector(dtype=u.dtype, length=REPLAY)
            for k in range(STATES):
                hs[k] = h[k]
            for i in range(PIECE):
                r = r0 + i
                dtv = sdt[r * CHANNELS + c]
                duv = sdu[r * CHANNELS + c]
                bv = shared_get4(sB, r * MAX_ROWS + g * STATES)
                for k in range(STATES):
                    e = exp2(dtv * a[k])
                    es[i * STATES + k] = e
                    hs[(i + 1) * STATES + k] = e * hs[i * STATES + k] + duv * bv[k]
            for ii in range(PIECE):
                i = PIECE - 1 - ii
                r = r0 + i
                dtv = sdt[r * CHANNELS + c]
                duv = sdu[r * CHANNELS + c]
                gv = sg[r * CHANNELS + c]
                bv = shared_get4(sB, r * MAX_ROWS + g * STATES)
                cv = shared_get4(sC, r * MAX_ROWS + g * STATES)
                acc1 = zero
                acc2 = zero
                for k in range(STATES):
                    dh = gv * cv[k] + q[k]  # dL/dh[t]
                    acc1 += dh * bv[k]
                    qk = es[i * STATES + k] * dh  # dL/dh[t-1] through the decay
                    q[k] = qk
                    rh = qk * hs[i * STATES + k]
                    acc2 += a[k] * rh
                    dA_acc[k] = dA_acc[k] + dtv * rh
                    # this lane's factors of the dB and dC terms (dh * dt u and g * h), summed over the
                    # warp's lanes after the piece
                    shared_put(xs, xbase + (i * 8 + k) * SUM_STRIDE + c, dh)
                    shared_put(xs, xbase + (i * 8 + 4 + k) * SUM_STRIDE + c, hs[(i + 1) * STATES + k])
                shared_put(red1, (g * WINDOW + r) * CHANNELS + c, acc1)
                shared_put(red2, (g * WINDOW + r) * CHANNELS + c, acc2)
            # the sums over the warp's 32 channels: lane c owns row c (step c // 8 of the piece, value c % 8)
            warp_sync()
            total = row_dot(xs, xbase + c * SUM_STRIDE, sdu, sg, (r0 + (c >> 3)) * CHANNELS, c & 4)
            t = t0 + r0 + (c >> 3)
            nx = n0 + (c & 3)
            if t < L and nx < N:
                if (c & 4) == 0:
                    dB_part[dtile, b, nx, t] = total
                else:
                    dC_part[dtile, b, nx, t] = total
            warp_sync()  # the next piece overwrites the buffer
        block_sync()
        # the rows this warp staged: sums over the warps, then du, ddelta (or the partial sums)
        for j in range(WINDOW):
            i = staged_row(j, g, groups, WINDOW)
            if i >= 0 and t0 + i < L and d < n_dim:
                s1 = zero
                s2 = zero
                for v in range(MAX_WARPS):
                    if v < groups:
                        s1 += red1[(v * WINDOW + i) * CHANNELS + c]
                        s2 += red2[(v * WINDOW + i) * CHANNELS + c]
                s2 = s2 * u.dtype(LN2)
                if direct != 0:
                    raw = sraw[i * CHANNELS + c]
                    uv = su[i * CHANNELS + c]
                    gv = sg[i * CHANNELS + c]
                    du[b, t0 + i, d] = sdt[i * CHANNELS + c] * s1 + skip * gv
                    ddv = (uv * s1 + s2) * softplus_slope(raw, use_softplus)
                    ddelta[b, t0 + i, d] = ddv
                    dD_acc += gv * uv
                    dbias_acc += ddv
                else:
                    s_part[2 * sblock, b, t0 + i, d] = s1
                    s_part[2 * sblock + 1, b, t0 + i, d] = s2
        # the next window's staging overwrites the buffers this one's finish reads
        block_sync()
    if d < n_dim:
        for k in range(STATES):
            if n0 + k < N:
                dA_part[b, n0 + k, d] = dA_acc[k]
        if direct != 0:
            if D.shape[0] > 0:
                wp.atomic_add(dD, d, dD_acc)
            if delta_bias.shape[0] > 0:
                wp.atomic_add(dbias, d, dbias_acc)


@wp.kernel
def finish_state_blocks(
    s_part: wp.array4d(dtype=Any),  # (2 * state_blocks, B, L, D): sum_n dh B, ln2 * sum_n (A log2 e) dh exp(dt A) h[t-1]
    u: wp.array3d(dtype=Any),  # (B, L, D)
    delta: wp.array3d(dtype=Any),  # (B, L, D) raw step
    delta_bias: wp.array(dtype=Any),  # (D,) or empty (loads as 0)
    use_softplus: int,
    dy: wp.array3d(dtype=Any),  # (B, L, D)
    z: wp.array3d(dtype=Any),  # (B, L, D) or empty
    has_z: int,
    y_pre: wp.array3d(dtype=Any),  # (B, L, D) when has_z
    D: wp.array(dtype=Any),  # (D,) or empty
    du: wp.array3d(dtype=Any),  # (B, L, D) out
    ddelta: wp.array3d(dtype=Any),  # (B, L, D) out
    dz: wp.array3d(dtype=Any),  # (B, L, D) out when has_z
    dD: wp.array(dtype=Any),  # (D,) accumulated (zeroed by the caller); empty without D
    dbias: wp.array(dtype=Any),  # (D,) accumulated; empty without delta_bias
):
    """The finish of :data:`tiled_backward` when several state blocks hold the states, in one pass.

    One thread per ``(b, WINDOW-step segment, d)``: adds the state blocks' partial sums (fixed
    order), then what the direct path does in the kernel: ``du = dt s1 + D g``, ``ddelta = (u s1 +
    s2) softplus'``, the gate's ``dz`` and ``g = dy silu(z)``, and one atomic add per thread into ``dD``
    and ``ddelta_bias``.  (This replaces three launches, ``sum_state_blocks``, ``backward_prepare`` and
    the per-channel time loop ``lane_backward_finish``: 0.29 ms at the paper's shape on an H100.)
    """
    b, seg, d = wp.tid()
    L = u.shape[1]
    zero = u.dtype(0.0)
    bias = load_or_zero(delta_bias, d)
    skip = load_or_zero(D, d)
    dD_acc = zero
    dbias_acc = zero
    for i in range(WINDOW):
        t = seg * WINDOW + i
        if t < L:
            s1 = zero
            s2 = zero
            for p in range(s_part.shape[0] // 2):
                s1 += s_part[2 * p, b, t, d]
                s2 += s_part[2 * p + 1, b, t, d]
            raw = delta[b, t, d] + bias
            gv = dy[b, t, d]
            if has_z != 0:
                zv = z[b, t, d]
                dz[b, t, d] = gv * gate_slope(zv, y_pre[b, t, d])
                gv = gv * silu(zv)
            uv = u[b, t, d]
            du[b, t, d] = step_size(raw, use_softplus) * s1 + skip * gv
            ddv = (uv * s1 + s2) * softplus_slope(raw, use_softplus)
            ddelta[b, t, d] = ddv
            dD_acc += gv * uv
            dbias_acc += ddv
    if D.shape[0] > 0:
        wp.atomic_add(dD, d, dD_acc)
    if delta_bias.shape[0] > 0:
        wp.atomic_add(dbias, d, dbias_acc)


@wp.kernel
def sum_channel_tiles(
    part: wp.array4d(dtype=Any),  # (n_dtiles, B, N, L)
    out: wp.array3d(dtype=Any),  # (B, N, L) out: sum over the tiles
):
    """``out = sum_j part[j]`` in a fixed order (deterministic)."""
    b, n, t = wp.tid()
    s = out.dtype(0.0)
    for j in range(part.shape[0]):
        s += part[j, b, n, t]
    out[b, n, t] = s


@wp.kernel
def sum_batch(
    part: wp.array3d(dtype=Any),  # (B, N, D)
    out: wp.array2d(dtype=Any),  # (D, N) out: sum over the batch
):
    """``out[d, n] = sum_b part[b, n, d]``."""
    n, d = wp.tid()
    s = out.dtype(0.0)
    for b in range(part.shape[0]):
        s += part[b, n, d]
    out[d, n] = s


def _declare_overloads() -> None:
    """Both float overloads up front."""
    for scalar in (wp.float32, wp.float64):
        a1, a2, a3, a4 = wp.array(dtype=scalar), wp.array2d(dtype=scalar), wp.array3d(dtype=scalar), wp.array4d(dtype=scalar)
        wp.overload(
            tiled_backward,
            {"u": a3, "delta": a3, "A": a2, "Bm": a3, "Cm": a3, "D": a1, "z": a3, "y_pre": a3, "delta_bias": a1, "dy": a3,
             "h_ckpt": a4, "q_end": a3, "du": a3, "ddelta": a3, "dz": a3, "dD": a1, "dbias": a1, "s_part": a4,
             "dA_part": a3, "dB_part": a4, "dC_part": a4},
        )
        wp.overload(
            finish_state_blocks,
            {"s_part": a4, "u": a3, "delta": a3, "delta_bias": a1, "dy": a3, "z": a3, "y_pre": a3, "D": a1, "du": a3,
             "ddelta": a3, "dz": a3, "dD": a1, "dbias": a1},
        )
        wp.overload(sum_channel_tiles, {"part": a4, "out": a3})
        wp.overload(sum_batch, {"part": a3, "out": a2})


_declare_overloads()
