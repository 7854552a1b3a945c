"""The GPU backward of the selective scan (``"tiled"``): the layout of :mod:`.scan_gpu`, run in reverse.

Same adjoint as :mod:`.scan_backward` (the formulas are there).  Launched like the tiled forward:
``wp.launch_tiled(dim=(batch, ceil(dim / 32), state_blocks), block_dim=32 * groups)``, thread
``(g, c)`` owning the :data:`~.scan_gpu.STATES` states ``n0 + k`` of channel ``d0 + c``.

The thread walks the sequence backwards one ``WINDOW`` (16 steps) at a time.  Per window the block
stages, in two phases: first the raw ``delta``, ``u``, ``dy`` and ``z`` of the window, each thread
loading its slots along ``u``'s contiguous axis (:func:`staging_slots`: 32 lanes on the channels of
a step for time-major sequences, 16 lanes on the steps of a channel for ``(batch, dim, L)`` ones,
so both read whole sectors and nothing is copied), every load predicated and independent (one
memory latency a window) into registers (in blocks of 8 warps during the previous window's finish,
so that the latency passes there), then into the history's free slots, swizzled (:func:`raw_slot`)
so that neither layout's stores conflict in a bank; then (after a barrier when staged along time)
each warp computes ``dt``, ``dt * u`` and ``g = dy * silu(z)`` (and writes ``dz``; ``u`` and the
softplus slope kept for the finish) for the rows it finishes, into ``[step, channel]`` buffers; the
``B``/``C`` rows go to ``[step, state row]`` buffers (a thread's 4 states at a step are one 128-bit
read); then one block barrier.  Shared
memory is written with :func:`~.scan_gpu.shared_put` (Warp's ``tile[i] = v`` adds a block barrier
after every store: ~44 a window in the first version of this kernel); the kernel's own barriers
(two a window, three when staged along time) are all it needs.

Each thread keeps a *history* of its states in shared memory, its own slots ``[step, thread, state]``
(128-bit stores and loads, no barrier): it advances the forward's checkpoint ``h_ckpt`` through the
window storing the state before every step, then runs the window's reverse steps from last to first,
reading each ``h[t-1]`` back; the adjoint ``q`` of its states is carried in registers across the whole
sequence, ``exp(dt A)`` is evaluated again in the reverse step (twice a state-step in all), and the
state after a step (the ``dC`` term) is the previous reverse step's ``h[t-1]``.  The history holds
:data:`HISTORY_STEPS` 16, 8 or 4 steps, the most whose block fits the device (16 on an H100: 106 KB a
block of 8 warps in float32, two blocks an SM); with 8 or 4 the window runs as 2 or 4 segments, each
advanced again from the checkpoint.  This replaced (measured on an H100, see the README) a replay of
4-step pieces from per-piece states kept in registers, which cost 44.6 instructions a state-step
against 35 now (sm_90, 256 threads, the whole window loop) and spilled at the 128-register cap.
Kernels are made per block size and history by :func:`tiled_backward` (the shared buffers are sized by
both).  Lanes past the last channel stage zeros, so they add nothing to the sums over channels.
The sums:

* over the states (``du``, ``ddelta``): per thread over its states into per-warp shared rows, then,
  after a second barrier, the warp that staged a row sums it over the warps and finishes it (``dt``,
  ``D``, softplus derivative) when one state block holds every state; else it writes partial sums, and
  the last of a ``(b, dtile)``'s state blocks to finish (an atomic ticket after a ``__threadfence``) adds
  them up in state-block order and finishes the whole sequence at the end of the kernel;
* over the channels (``dB``, ``dC``): at every step the 8 values of a thread (4 ``dB`` and 4 ``dC``
  terms) are summed over the 32 lanes of its warp by :func:`lane_sums` (a transposing butterfly of
  warp shuffles: 9 shuffles for 8 sums); every 4 steps each lane stores one of the 32 sums (8 rows x 4
  steps), one partial sum per 32-channel tile;
  :data:`sum_channel_tiles` adds the tiles up (deterministic, no atomics);
* over batch and time (``dA``): in registers over time, one partial per batch element, summed by
  :data:`sum_batch`.  ``dD`` and ``ddelta_bias``: per-thread sums over its rows, one atomic add each.

Global memory goes through the byte-offset helpers of :mod:`.scan_gpu` (no per-axis negative-index
wrap), like the forward.

On CPU the kernel runs as Warp's cooperative fibers (slowly, for testing): :func:`lane_sums` then
exchanges the lanes' values through memory between two block barriers.
"""

from __future__ import annotations

import functools
from typing import Any

import warp as wp

from .scan_forward import WINDOW, gate_slope, sigmoid
from .scan_gpu import (
    _GET4_F32,
    _GET4_F64,
    CHANNELS,
    LOG2E,
    STATES,
    block_sync,
    exp2,
    last_to_arrive,
    load_at,
    load_cg,
    load_or_zero,
    offset3,
    offset4,
    shared_put,
    staged_row,
    step_size,
    store_at,
    sum_over_warps,
    thread_layout,
)

__all__ = ["HISTORY_STEPS", "HISTORY_STEPS_FOR_GROUPS", "LN2", "backward_shared_elements", "history_fits_staging",
           "lane_sums", "sum_batch", "sum_channel_tiles", "tiled_backward"]

wp.set_module_options({"enable_backward": False})

_LANE_SUMS = """
#if defined(__CUDA_ARCH__)
    // transposing butterfly: after the rounds of offset 16, 8 and 4 lane l holds, summed over the
    // lanes that differ from it in bits 4..2, value (l >> 2) & 7; offsets 2 and 1 finish the sum
    const unsigned full = 0xffffffffu;
    const int lane = threadIdx.x & 31;
    T w[4], x[2];
    const bool up16 = lane & 16;
    for (int j = 0; j < 4; ++j) {
        const T send = up16 ? v[j] : v[j + 4];
        w[j] = (up16 ? v[j + 4] : v[j]) + __shfl_xor_sync(full, send, 16);
    }
    const bool up8 = lane & 8;
    for (int j = 0; j < 2; ++j) {
        const T send = up8 ? w[j] : w[j + 2];
        x[j] = (up8 ? w[j + 2] : w[j]) + __shfl_xor_sync(full, send, 8);
    }
    const bool up4 = lane & 4;
    T r = (up4 ? x[1] : x[0]) + __shfl_xor_sync(full, up4 ? x[0] : x[1], 4);
    r += __shfl_xor_sync(full, r, 2);
    r += __shfl_xor_sync(full, r, 1);
    return r;
#else
    // CPU fibers: the lanes of a block run in turn on one thread; exchange through memory
    static T scratch[1024 * 8];
    const int tid = WP_TILE_THREAD_IDX;
    for (int j = 0; j < 8; ++j)
        scratch[tid * 8 + j] = v[j];
    WP_TILE_SYNC();
    const int base = tid & ~31;
    const int j = (tid >> 2) & 7;
    T s = 0;
    for (int l = 0; l < 32; ++l)
        s += scratch[(base + l) * 8 + j];
    WP_TILE_SYNC();
    return s;
#endif
"""


@wp.func_native(_LANE_SUMS.replace("T ", "wp::float32 "))
def lane_sums(v: wp.types.vector(length=8, dtype=wp.float32)) -> wp.float32:
    """Sum of ``v[(lane >> 2) & 7]`` over the 32 lanes of the calling warp (every lane must call it)."""
    ...


@wp.func_native(_LANE_SUMS.replace("T ", "wp::float64 "))
def lane_sums(v: wp.types.vector(length=8, dtype=wp.float64)) -> wp.float64:  # noqa: F811 (float64 overload)
    """Float64 overload of :func:`lane_sums`."""
    ...


#: steps of a window whose states each thread keeps in shared memory at once, from most to fewest: the launcher
#: takes the first whose block fits the device (:func:`backward_history`).  With the whole window (16) a window
#: is advanced from its checkpoint once and never replayed; with 8 or 4 the window runs as 2 or 4 segments, each
#: advanced again from the checkpoint (1.5 or 2.5 forward steps a step)
HISTORY_STEPS = (16, 8, 4)
#: flat size of the [step, channel] buffers over a window (dt, dt * u, g)
WINDOW_CHANNELS = wp.constant(int(WINDOW) * int(CHANNELS))
# each thread stages two B and two C values a window: a warp's STATES rows x WINDOW steps are 2 x its 32 lanes
assert int(STATES) * int(WINDOW) == 64
#: ``ln 2``: ``sum_n A[n] x = ln2 * sum_n (A[n] log2 e) x``
LN2 = 0.6931471805599453


def history_fits_staging(groups: int, history: int) -> bool:
    """Whether the history of a block (``history x 32 groups x 4`` elements) can hold a window's raw staging of
    ``delta``, ``u``, ``dy`` and ``z`` (4 x 512 elements), which it does between the windows' states."""
    return history * int(CHANNELS) * groups * int(STATES) >= 4 * int(WINDOW_CHANNELS)


#: the histories allowed for blocks of 1, 2, 4 and 8 warps, longest first
HISTORY_STEPS_FOR_GROUPS = {gr: tuple(h for h in HISTORY_STEPS if history_fits_staging(gr, h)) for gr in (1, 2, 4, 8)}


def backward_shared_elements(groups: int, history: int) -> int:
    """Shared-memory elements of one block of :func:`tiled_backward` ``(groups, history)`` (a test checks them
    against the kernel's ``wp.tile_empty`` buffers): ``dt``, ``dt * u``, ``g``, ``u`` and the softplus slope
    ([step, channel]), ``B`` and ``C`` ([step, state row]), the two per-warp sums ([warp, step, channel]) and the
    states of ``history`` steps ([step, thread, state]); plus one ``int`` (the block's ticket), not counted.
    Float32 bytes for 8 warps: 110 / 78 / 62 KB for a history of 16 / 8 / 4 (two blocks an SM on an H100)."""
    threads = int(CHANNELS) * groups
    return (5 * int(WINDOW_CHANNELS) + 2 * int(WINDOW) * groups * int(STATES) + 2 * groups * int(WINDOW_CHANNELS)
            + history * threads * int(STATES))


# 128-bit shared loads and stores of a thread's 4 states: native functions need concrete tile types, so one
# overload per buffer shape the kernels allocate (the B/C rows of 1-8 warps, the histories); the loads are the
# forward's snippets (scan_gpu.shared_get4, on its one B/C shape)
_PUT4 = """
#if defined(__CUDA_ARCH__)
    {vec}* p = reinterpret_cast<{vec}*>(t.data.ptr + i);
    {stores}
#else
    for (int k = 0; k < 4; ++k)
        t.data.ptr[i + k] = v[k];
#endif
"""
_PUT4_F32 = _PUT4.format(vec="float4", stores="p[0] = make_float4(v[0], v[1], v[2], v[3]);")
_PUT4_F64 = _PUT4.format(vec="double2", stores="p[0] = make_double2(v[0], v[1]); p[1] = make_double2(v[2], v[3]);")

_SHAPE = 0  # the shape of the overload being declared (read by the annotations below when each is declared)
for _SHAPE in sorted({int(WINDOW) * gr * int(STATES) for gr in (1, 2, 4, 8)}
                     | {h * int(CHANNELS) * gr * int(STATES) for h in HISTORY_STEPS for gr in (1, 2, 4, 8)}):

    @wp.func_native(_GET4_F32)
    def shared_get4(t: wp.tile(dtype=wp.float32, shape=(_SHAPE,)), i: int) -> wp.vec4f:
        """``t[i : i + 4]`` as one 128-bit shared load (``i`` a multiple of 4)."""
        ...

    @wp.func_native(_GET4_F64)
    def shared_get4(t: wp.tile(dtype=wp.float64, shape=(_SHAPE,)), i: int) -> wp.vec4d:  # noqa: F811
        """Float64 overload of :func:`shared_get4` (two 128-bit loads)."""
        ...

    @wp.func_native(_PUT4_F32)
    def shared_put4(t: wp.tile(dtype=wp.float32, shape=(_SHAPE,)), i: int, v: wp.vec4f):
        """``t[i : i + 4] = v`` as one 128-bit shared store, without a block barrier (``i`` a multiple of 4)."""
        ...

    @wp.func_native(_PUT4_F64)
    def shared_put4(t: wp.tile(dtype=wp.float64, shape=(_SHAPE,)), i: int, v: wp.vec4d):  # noqa: F811
        """Float64 overload of :func:`shared_put4`."""
        ...


@wp.func
def load_if(valid: bool, x: Any, offset: wp.int64):
    """The element of ``x`` at byte ``offset`` (:func:`~.scan_gpu.load_at`) where ``valid``, else 0."""
    v = x.dtype(0.0)
    if valid:
        v = load_at(x, offset)
    return v


@wp.func
def softplus_slope(x: Any, use_softplus: int):
    """d softplus(x) / dx = sigmoid(x) (1 above 20, like the forward), or 1 without the softplus."""
    if use_softplus == 0 or x > type(x)(20.0):
        return type(x)(1.0)
    return sigmoid(x)


@wp.func
def silu(z: Any):
    return z * sigmoid(z)


@wp.func
def finish_step(du: Any, ddelta: Any, b: int, t: int, d: int, dt: Any, slope: Any, uv: Any, gv: Any, s1: Any, s2: Any,
                skip: Any):
    """Store ``du = dt s1 + D g`` and ``ddelta = (u s1 + s2) softplus'(raw)`` of element ``(b, t, d)``, from the sums
    over its states ``s1 = sum_n dh B`` and ``s2 = sum_n A dh exp(dt A) h[t-1]``; returns ``ddelta`` (its ``dbias``
    term).  The one finish of both the direct window finish and the last state block's."""
    store_at(du, offset3(du, b, t, d), dt * s1 + skip * gv)
    ddv = (uv * s1 + s2) * slope
    store_at(ddelta, offset3(ddelta, b, t, d), ddv)
    return ddv


@wp.func
def raw_slot(i: int, ch: int):
    """Where element ``(step i, channel ch)`` of a window's raw staging lies in its ``[step, channel]`` buffer,
    the channel XOR-swizzled by ``2 i``: a warp storing along time (16 steps of 2 channels, an even and an odd)
    or along the channels (one step) hits 32 different banks (unswizzled, the 16 steps of a channel share one:
    a 16-way conflict)."""
    return i * CHANNELS + (ch ^ (i << 1))


@wp.func
def staging_slots(lane: int, g: int, c: int, groups: int, time_contiguous: int):
    """Which of a window's ``WINDOW x CHANNELS`` elements of one sequence thread ``lane`` stages:
    ``(i, ch, di, dch)``, slot ``j`` being step ``i + j di`` of channel ``ch + j dch`` (``WINDOW / groups`` slots).

    Both layouts read whole sectors: with channels contiguous in memory the lanes of warp ``g`` take the 32
    channels of steps ``g, g + groups, ...`` (the rows it finishes); with time contiguous (a ``(batch, dim, L)``
    tensor seen as ``(batch, L, dim)``) 16 consecutive lanes take the 16 steps of one channel, a warp two channels.
    """
    if time_contiguous == 0:
        return g, c, groups, 0
    return lane & (WINDOW - 1), lane >> 4, 0, 2 * groups  # (lane >> 4: lane // WINDOW)


@functools.lru_cache(maxsize=None)
def tiled_backward(groups: int, history: int) -> wp.Kernel:
    """The tiled backward for blocks of ``groups`` warps keeping ``history`` steps of states (see the module
    docstring); launched with ``block_dim = 32 * groups``.  One kernel (and Warp module) per pair, made once."""
    if groups not in (1, 2, 4, 8) or history not in HISTORY_STEPS:
        raise ValueError(f"groups must be 1, 2, 4 or 8 and history one of {HISTORY_STEPS}, got {groups}, {history}")
    threads = int(CHANNELS) * groups
    if not history_fits_staging(groups, history):
        raise ValueError(f"a history of {history} steps in blocks of {groups} warps cannot hold a window's staging "
                         f"({HISTORY_STEPS_FOR_GROUPS[groups]} are allowed)")
    GROUPS = wp.constant(groups)
    ROWS = wp.constant(groups * int(STATES))  # state rows of the block at one step
    STATE_ROWS = wp.constant(int(WINDOW) * groups * int(STATES))
    WARP_WINDOW_CHANNELS = wp.constant(groups * int(WINDOW_CHANNELS))
    HISTORY = wp.constant(history)
    SEGMENTS = wp.constant(int(WINDOW) // history)
    HISTORY_STATES = wp.constant(history * threads * int(STATES))
    SLOTS = wp.constant(int(WINDOW) // groups)  # staging slots of a thread per sequence and window
    # only blocks of 8 warps (N > 16) can be one of several state blocks (N > 32): the finishing tail is theirs alone,
    # and so is the prefetch a window ahead (measured on an H200: 5% faster at the paper's shape, 7% slower with 4
    # warps, whose 24 prefetched values spill; see the README)
    SPLIT = wp.constant(int(groups == 8))
    PREFETCH = wp.constant(int(groups == 8))

    @wp.kernel(name=f"tiled_backward_{groups}w{history}h", module="unique", enable_backward=False,
               module_options={"fast_math": True}, cuda_max_registers=128)
    def kernel(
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
        dy: wp.array3d(dtype=Any),  # (B, L, D) dL/dy
        seq_tc: int,  # 1: the sequences' time axis is contiguous in memory ((B, D, L) tensors): staged along time
        h_ckpt: wp.array4d(dtype=Any),  # (B, nW, N, D) state before each window (saved by the forward)
        q_end: wp.array3d(dtype=Any),  # (B, D, N) dL/d last_state, or empty
        has_q_end: int,
        direct: int,  # 1: one state block holds every state: finish du/ddelta/dD/dbias window by window
        du: wp.array3d(dtype=Any),  # (B, L, D) out
        ddelta: wp.array3d(dtype=Any),  # (B, L, D) out
        dz: wp.array3d(dtype=Any),  # (B, L, D) out when has_z (written by state block 0)
        dD: wp.array(dtype=Any),  # (D,) accumulated (zeroed by the caller); empty without D
        dbias: wp.array(dtype=Any),  # (D,) accumulated (zeroed by the caller); empty without delta_bias
        s_part: wp.array4d(dtype=Any),  # (2 * state_blocks, B, L, D) when not direct: sums over each block's states
        arrivals: wp.array2d(dtype=wp.int32),  # (B, n_dtiles) zeros when not direct: state blocks done
        dA_part: wp.array3d(dtype=Any),  # (B, N, D) out: sum over t of dA terms
        dB_part: wp.array4d(dtype=Any),  # (n_dtiles, B, N, L) out: sum over the tile's channels
        dC_part: wp.array4d(dtype=Any),  # (n_dtiles, B, N, L) out
    ):
        b, dtile, sblock, lane = wp.tid()
        L = u.shape[1]
        n_dim = u.shape[2]
        N = A.shape[1]
        c, g, d, dc, n0, groups_ = thread_layout(lane, dtile, sblock, n_dim)
        zero = u.dtype(0.0)
        # the two B/C elements this thread stages each window: state row c // 8 of its warp, steps c % 8 and c % 8 + 8
        kb = c >> 3
        ib = c & 7
        nb = n0 + kb
        nbc = wp.min(nb, N - 1)
        # the dB / dC sums this lane stores, once every 4 steps: row (c // 4) % 8 of the butterfly's 8 (4 dB,
        # then 4 dC rows of the warp's states), step c % 4 of the 4
        jb = (c >> 2) & 7
        nB = n0 + jb
        nC = n0 + jb - 4
        storeB = jb < 4 and nB < N
        storeC = jb >= 4 and nC < N
        oB = offset4(dB_part, dtile, b, wp.min(nB, N - 1), 0)
        oC = offset4(dC_part, dtile, b, wp.max(wp.min(nC, N - 1), 0), 0)
        a = wp.vector(dtype=u.dtype, length=STATES)  # A * log2(e)
        q = wp.vector(dtype=u.dtype, length=STATES)  # adjoint of h flowing back into the current step
        dA_acc = wp.vector(dtype=u.dtype, length=STATES)
        for k in range(STATES):
            if n0 + k < N:
                a[k] = A[dc, n0 + k] * u.dtype(LOG2E)
                if has_q_end != 0 and d < n_dim:
                    q[k] = q_end[b, dc, n0 + k]
        bias = load_or_zero(delta_bias, dc)
        skip = load_or_zero(D, dc)
        # flat shared buffers, written with shared_put (no block barrier per store, unlike Warp's tile[i] = v):
        # the block_sync()s of a window (two, three when staged along time) order every write before its reads,
        # and a window's reads of the per-warp sums before the next window's writes.  Uninitialised (tile_empty):
        # every element is written before it is read, and zeroing 110 KB cost 7% of the kernel's instructions at
        # the paper's shape (5 windows a block; Nsight source counters on an H200)
        sdt = wp.tile_empty(shape=(WINDOW_CHANNELS,), dtype=u.dtype, storage="shared")  # dt, [step, channel]
        sdu = wp.tile_empty(shape=(WINDOW_CHANNELS,), dtype=u.dtype, storage="shared")  # dt * u
        sg = wp.tile_empty(shape=(WINDOW_CHANNELS,), dtype=u.dtype, storage="shared")  # dy * silu(z)
        suv = wp.tile_empty(shape=(WINDOW_CHANNELS,), dtype=u.dtype, storage="shared")  # u (the direct finish)
        sslope = wp.tile_empty(shape=(WINDOW_CHANNELS,), dtype=u.dtype, storage="shared")  # d softplus / dx
        sB = wp.tile_empty(shape=(STATE_ROWS,), dtype=u.dtype, storage="shared")  # [step, state row]
        sC = wp.tile_empty(shape=(STATE_ROWS,), dtype=u.dtype, storage="shared")
        red1 = wp.tile_empty(shape=(WARP_WINDOW_CHANNELS,), dtype=u.dtype, storage="shared")  # per warp: sum_n dh B
        red2 = wp.tile_empty(shape=(WARP_WINDOW_CHANNELS,), dtype=u.dtype, storage="shared")  # sum_n (A log2 e) dh e h
        # the states before each step of a segment, [step, thread, state]: this thread's own slots (no barrier)
        hist = wp.tile_empty(shape=(HISTORY_STATES,), dtype=u.dtype, storage="shared")
        ticket = wp.tile_empty(shape=(1,), dtype=int, storage="shared")  # this block's arrival (not direct)
        d0 = dtile * CHANNELS
        # the window elements this thread stages (staging_slots): slot j is step i0 + j * ji of channel ch0 + j * jc
        i0, ch0, ji, jc = staging_slots(lane, g, c, GROUPS, seq_tc)
        js_d = offset3(delta, 0, ji, jc)  # byte offsets from slot to slot (uniform)
        js_u = offset3(u, 0, ji, jc)
        js_y = offset3(dy, 0, ji, jc)
        js_z = offset3(z, 0, ji, jc)
        # what a window reads from global memory (raw delta, u, dy, z of the thread's staging slots, its two B and
        # two C elements, its states' checkpoint), loaded into registers the iteration before it is staged
        pre_d = wp.vector(dtype=u.dtype, length=SLOTS)
        pre_u = wp.vector(dtype=u.dtype, length=SLOTS)
        pre_y = wp.vector(dtype=u.dtype, length=SLOTS)
        pre_z = wp.vector(dtype=u.dtype, length=SLOTS)
        pre_bc = wp.vector(dtype=u.dtype, length=4)
        pre_h = wp.vector(dtype=u.dtype, length=STATES)
        dD_acc = zero
        dbias_acc = zero
        n_win = (L + WINDOW - 1) // WINDOW
        # iteration wi computes window w = n_win - wi (none in the first iteration).  With PREFETCH the loads of window
        # w - 1 are issued right after w's reverse steps, so that their memory latency passes during w's finish
        # instead of stalling w - 1's staging (long-scoreboard stalls were 18% of the samples before, Nsight on an
        # H200 at the paper's shape); else each window's loads come just before its staging
        for wi in range(n_win + 1):
            w = n_win - wi
            t0 = w * WINDOW
            if wi > 0:
                # stage window w: its raw [step, channel] elements into the history's first slots (free until the
                # window's states are stored), swizzled (raw_slot) so that neither layout's stores conflict in a bank
                for j in range(SLOTS):
                    slot = raw_slot(i0 + j * ji, ch0 + j * jc)
                    shared_put(hist, slot, pre_d[j])
                    shared_put(hist, WINDOW_CHANNELS + slot, pre_u[j])
                    shared_put(hist, 2 * WINDOW_CHANNELS + slot, pre_y[j])
                    if has_z != 0:
                        shared_put(hist, 3 * WINDOW_CHANNELS + slot, pre_z[j])
                if seq_tc != 0:  # (else each thread computes on the elements it staged)
                    block_sync()
                # then the rows this warp stages (and finishes), one channel a lane: dt (0 past L), dt * u,
                # g = dy * silu(z) (and dz)
                for j in range(WINDOW):
                    i = staged_row(j, g, GROUPS, WINDOW)
                    if i >= 0:
                        slot = raw_slot(i, c)
                        raw = hist[slot] + bias
                        uv = hist[WINDOW_CHANNELS + slot]
                        dyv = hist[2 * WINDOW_CHANNELS + slot]
                        dtv = zero
                        gv = zero
                        if t0 + i < L and d < n_dim:  # lanes past the last channel must add nothing to dB / dC
                            dtv = step_size(raw, use_softplus)
                            gv = dyv
                            if has_z != 0:
                                zv = hist[3 * WINDOW_CHANNELS + slot]
                                gv = dyv * silu(zv)
                                if sblock == 0:
                                    pre = load_at(y_pre, offset3(y_pre, b, t0 + i, d))
                                    store_at(dz, offset3(dz, b, t0 + i, d), dyv * gate_slope(zv, pre))
                        row = (i & (WINDOW - 1)) * CHANNELS + c
                        shared_put(sdt, row, dtv)
                        shared_put(sdu, row, dtv * uv)
                        shared_put(sg, row, gv)
                        if direct != 0:  # (in shared memory, not 32 registers held through the window)
                            shared_put(suv, row, uv)
                            shared_put(sslope, row, softplus_slope(raw, use_softplus))
                rowb = ib * ROWS + g * STATES + kb  # [step, state row]: steps ib and ib + 8 of state row kb
                shared_put(sB, rowb, pre_bc[0])
                shared_put(sB, rowb + 8 * ROWS, pre_bc[1])
                shared_put(sC, rowb, pre_bc[2])
                shared_put(sC, rowb + 8 * ROWS, pre_bc[3])
                h0 = pre_h
                block_sync()
                mine = zero  # this lane's dB / dC sum of the current 4 steps
                for ss in range(SEGMENTS):  # unrolled: the segments of the window, from last to first
                    r0 = (SEGMENTS - 1 - ss) * HISTORY
                    # advance the checkpoint to the segment's end, keeping the state before each of its steps
                    h = wp.vector(dtype=u.dtype, length=STATES)
                    for k in range(STATES):
                        h[k] = h0[k]
                    for i in range(WINDOW):  # unrolled; the steps past the segment fold away
                        if i < r0 + HISTORY:
                            if i >= r0:
                                shared_put4(hist, ((i - r0) * threads + lane) * STATES, h)
                            dtv = sdt[i * CHANNELS + c]
                            duv = sdu[i * CHANNELS + c]
                            bv = shared_get4(sB, i * ROWS + g * STATES)
                            for k in range(STATES):
                                h[k] = exp2(dtv * a[k]) * h[k] + duv * bv[k]
                    # the reverse steps of the segment; hn = the state after the step (its dC term)
                    hn = h
                    for ii in range(HISTORY):
                        i = r0 + HISTORY - 1 - ii
                        hp = shared_get4(hist, ((i - r0) * threads + lane) * STATES)  # the state before step i
                        dtv = sdt[i * CHANNELS + c]
                        duv = sdu[i * CHANNELS + c]
                        gv = sg[i * CHANNELS + c]
                        bs = shared_get4(sB, i * ROWS + g * STATES)
                        cs = shared_get4(sC, i * ROWS + g * STATES)
                        terms = wp.vector(dtype=u.dtype, length=8)  # 4 dB terms, then 4 dC terms
                        acc1 = zero
                        acc2 = zero
                        for k in range(STATES):
                            e = exp2(dtv * a[k])
                            dh = gv * cs[k] + q[k]
                            acc1 += dh * bs[k]
                            qk = e * dh
                            q[k] = qk
                            rh = qk * hp[k]
                            acc2 += a[k] * rh
                            dA_acc[k] = dA_acc[k] + dtv * rh
                            terms[k] = dh * duv
                            terms[k + 4] = gv * hn[k]
                        hn = hp
                        shared_put(red1, (g * WINDOW + i) * CHANNELS + c, acc1)
                        shared_put(red2, (g * WINDOW + i) * CHANNELS + c, acc2)
                        total = lane_sums(terms)
                        if (c & 3) == (i & 3):
                            mine = total
                        if (i & 3) == 0:  # every 4 steps: each lane stores one of the 32 sums (8 rows x 4 steps)
                            t = t0 + i + (c & 3)
                            if t < L:
                                if storeB:
                                    store_at(dB_part, oB + offset4(dB_part, 0, 0, 0, t), mine)
                                if storeC:
                                    store_at(dC_part, oC + offset4(dC_part, 0, 0, 0, t), mine)
            # the loads of window w - 1 (into registers, for its staging) and the finish of window w, in the order
            # PREFETCH picks (the loop unrolls, each pass keeping one of the two): loads first, in flight during the
            # finish and the next staging's barriers, or finish first, the loads just before they are staged
            for order in range(2):
                if order == 1 - PREFETCH and wi < n_win:
                    tn = t0 - WINDOW
                    o_d = offset3(delta, b, tn + i0, d0 + ch0)
                    o_u = offset3(u, b, tn + i0, d0 + ch0)
                    o_y = offset3(dy, b, tn + i0, d0 + ch0)
                    o_z = offset3(z, b, tn + i0, d0 + ch0)
                    # every load independent and predicated, not branched around, so all are issued at once
                    for j in range(SLOTS):
                        valid = tn + i0 + j * ji < L and d0 + ch0 + j * jc < n_dim
                        pre_d[j] = load_if(valid, delta, o_d + wp.int64(j) * js_d)
                        pre_u[j] = load_if(valid, u, o_u + wp.int64(j) * js_u)
                        pre_y[j] = load_if(valid, dy, o_y + wp.int64(j) * js_y)
                        pre_z[j] = load_if(valid and has_z != 0, z, o_z + wp.int64(j) * js_z)
                    ob = offset3(Bm, b, nbc, tn + ib)
                    oc = offset3(Cm, b, nbc, tn + ib)
                    pre_bc[0] = load_if(nb < N and tn + ib < L, Bm, ob)  # B at steps ib and ib + 8, then C
                    pre_bc[1] = load_if(nb < N and tn + ib + 8 < L, Bm, ob + offset3(Bm, 0, 0, 8))
                    pre_bc[2] = load_if(nb < N and tn + ib < L, Cm, oc)
                    pre_bc[3] = load_if(nb < N and tn + ib + 8 < L, Cm, oc + offset3(Cm, 0, 0, 8))
                    ock = offset4(h_ckpt, b, w - 1, n0, dc)
                    for k in range(STATES):
                        pre_h[k] = load_if(n0 + k < N, h_ckpt, ock + offset4(h_ckpt, 0, 0, k, 0))
                if order == PREFETCH and wi > 0:
                    block_sync()
                    # the rows this warp staged: sums over the warps, then du, ddelta (or the partial sums)
                    for j in range(WINDOW):
                        i = staged_row(j, g, GROUPS, WINDOW)
                        if i >= 0 and t0 + i < L and d < n_dim:
                            # (i & 15 == i here: the mask shows the compiler the shared indices are >= 0, which drops
                            # the negative-index wrap Warp emits on every tile read)
                            row = (i & (WINDOW - 1)) * CHANNELS + c
                            s1 = sum_over_warps(red1, row, GROUPS, WINDOW_CHANNELS, zero)
                            s2 = sum_over_warps(red2, row, GROUPS, WINDOW_CHANNELS, zero) * u.dtype(LN2)
                            if direct != 0:
                                # (this warp computed the row's dt and g; no thread rewrites them before the next window's
                                # second barrier, or, staged along time, its first)
                                gv = sg[row]
                                dtv = sdt[row]
                                uv = suv[row]
                                ddv = finish_step(du, ddelta, b, t0 + i, d, dtv, sslope[row], uv, gv, s1, s2, skip)
                                dD_acc += gv * uv
                                dbias_acc += ddv
                            else:
                                store_at(s_part, offset4(s_part, 2 * sblock, b, t0 + i, d), s1)
                                store_at(s_part, offset4(s_part, 2 * sblock + 1, b, t0 + i, d), s2)
        if d < n_dim:
            for k in range(STATES):
                if n0 + k < N:
                    dA_part[b, n0 + k, d] = dA_acc[k]
        finishes = direct
        if SPLIT != 0 and direct == 0:
            # several state blocks: the last of the (b, dtile)'s blocks to get here adds their partial sums up, in
            # state-block order (deterministic), and finishes du / ddelta / dD / dbias of the whole sequence (three
            # kernels before; the sums are read while the other blocks compute, mostly from L2: a (b, dtile)'s state
            # blocks are adjacent in the launch)
            n_sblocks = s_part.shape[0] // 2
            if last_to_arrive(arrivals, b, dtile, lane, ticket, n_sblocks):
                finishes = 1
                part = offset4(s_part, 1, 0, 0, 0)  # from one partial sum to the next (bytes)
                for t in range(g, L, 2 * GROUPS):
                    # two rows a pass, t and t + GROUPS, every load of both issued before any store (the compiler
                    # cannot move a load above a store to another array); addresses clamped to valid elements
                    t2 = wp.min(t + GROUPS, L - 1)
                    o1 = offset4(s_part, 0, b, t, dc)
                    o2 = offset4(s_part, 0, b, t2, dc)
                    s = wp.vector(dtype=u.dtype, length=4)  # s1, s2 of row t, then of row t + GROUPS
                    for p in range(n_sblocks):
                        op = wp.int64(2 * p) * part
                        s[0] += load_cg(s_part, o1 + op)
                        s[1] += load_cg(s_part, o1 + op + part)
                        s[2] += load_cg(s_part, o2 + op)
                        s[3] += load_cg(s_part, o2 + op + part)
                    raw1 = load_at(delta, offset3(delta, b, t, dc)) + bias
                    raw2 = load_at(delta, offset3(delta, b, t2, dc)) + bias
                    u1 = load_at(u, offset3(u, b, t, dc))
                    u2 = load_at(u, offset3(u, b, t2, dc))
                    g1 = load_at(dy, offset3(dy, b, t, dc))
                    g2 = load_at(dy, offset3(dy, b, t2, dc))
                    if has_z != 0:
                        g1 = g1 * silu(load_at(z, offset3(z, b, t, dc)))
                        g2 = g2 * silu(load_at(z, offset3(z, b, t2, dc)))
                    if d < n_dim:
                        dD_acc += g1 * u1
                        dbias_acc += finish_step(du, ddelta, b, t, d, step_size(raw1, use_softplus),
                                                 softplus_slope(raw1, use_softplus), u1, g1, s[0], s[1], skip)
                        if t + GROUPS < L:
                            dD_acc += g2 * u2
                            dbias_acc += finish_step(du, ddelta, b, t2, d, step_size(raw2, use_softplus),
                                                     softplus_slope(raw2, use_softplus), u2, g2, s[2], s[3], skip)
        if finishes != 0 and d < n_dim:
            if D.shape[0] > 0:
                wp.atomic_add(dD, d, dD_acc)
            if delta_bias.shape[0] > 0:
                wp.atomic_add(dbias, d, dbias_acc)

    for scalar in (wp.float32, wp.float64):
        a1, a2, a3, a4 = wp.array(dtype=scalar), wp.array2d(dtype=scalar), wp.array3d(dtype=scalar), wp.array4d(dtype=scalar)
        wp.overload(
            kernel,
            {"u": a3, "delta": a3, "A": a2, "Bm": a3, "Cm": a3, "D": a1, "z": a3, "y_pre": a3, "delta_bias": a1, "dy": a3,
             "h_ckpt": a4, "q_end": a3, "du": a3, "ddelta": a3, "dz": a3, "dD": a1, "dbias": a1, "s_part": a4,
             "dA_part": a3, "dB_part": a4, "dC_part": a4},
        )
    return kernel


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
    """Both float overloads of the summing kernels up front (each :func:`tiled_backward` declares its own)."""
    for scalar in (wp.float32, wp.float64):
        a2, a3, a4 = wp.array2d(dtype=scalar), wp.array3d(dtype=scalar), wp.array4d(dtype=scalar)
        wp.overload(sum_channel_tiles, {"part": a4, "out": a3})
        wp.overload(sum_batch, {"part": a3, "out": a2})


_declare_overloads()
