"""The GPU forward of the selective scan (``"tiled"``): states in registers, channels across lanes.

Same recurrence and outputs as :mod:`.scan_forward` (see there).  Launched with
``wp.launch_tiled(dim=(batch, ceil(dim / CHANNELS), state_blocks), block_dim=32 * groups)``,
``groups`` at most :data:`MAX_WARPS` = 8:

* a block owns ``CHANNELS`` = 32 consecutive channels (one per lane of a warp) and
  ``groups * STATES`` states (one group of :data:`STATES` = 4 states per warp); thread ``(g, c)``
  keeps the states ``n0 + g * STATES + k`` of channel ``d0 + c`` in registers for the whole sequence;
* time runs in chunks of :data:`CHUNK` = 8 steps, **software-pipelined**: each thread holds in
  registers the raw inputs of the next chunk (its staging slots of ``delta``, ``u``, ``z`` and one
  ``B`` and one ``C`` value), issued right after the current chunk is staged, so the loads are in
  flight while the chunk's steps run.  Staging writes ``dt = softplus(delta + bias)``, ``u``, ``z``
  and the ``B``/``C`` rows into shared memory; one block barrier; the steps (per step two scalar and
  two 128-bit shared loads - a thread's 4 states of ``B`` and of ``C`` are adjacent -, per state one
  ``exp2`` and multiply-adds, no global access, no branch); each thread's ``sum_k C h`` per step goes
  to a per-warp shared row; a second barrier; the warp that owns a step sums its row over the warps,
  adds ``D u`` and the gate ``silu(z)`` and stores it.  ``u`` and ``z`` are double-buffered by chunk
  parity (the finish of chunk ``j`` reads them while a faster warp stages chunk ``j + 1``); the state
  before every ``WINDOW`` = 16 steps is stored for the backward when asked;
* **two block barriers a chunk, and only two**: shared memory is written with :func:`shared_put`,
  not Warp's ``tile[i] = v``, which synchronises the whole block after every element store (the
  previous version therefore ran 14 barriers a chunk, not the 2 its code showed: read in its sm_90
  machine code with ``../shared/tools/kernel-registers``' build and ``cuobjdump``);
* each sequence is staged along its contiguous axis (:func:`staged_element`): for a time-major
  array the lanes read 32 consecutive channels of one step, for a ``(batch, dim, L)`` tensor seen as
  ``(batch, L, dim)`` consecutive lanes read consecutive steps of one channel; both read whole
  32-byte sectors, so the torch API passes ``(batch, dim, L)`` inputs without transposing them;
* with more states than one block holds (``N > 8 * STATES``), several state blocks write partial
  sums that :data:`~.scan_forward.scan_finish` adds up (skip term and gate there).

Why this layout: the sequential kernel (:mod:`.scan_forward`) costs ~35 instructions per
state-step on a GPU (Warp's array indexing with run-time strides recomputed per access, a branch
per state, the ``expf`` fix-up code, a global load per B/C value) at 254 registers a thread.  Here
``exp`` is one ``MUFU.EX2`` (``exp(x) = exp2(x log2 e)`` with ``log2 e`` folded into ``A`` once; the
module is compiled with ``fast_math``).  Loads past ``N`` or ``L`` are skipped (zeros); steps past
``L`` in the last chunk run with ``dt = 0`` (state unchanged) and their outputs are not stored.

Addressing: global memory is read and written through :func:`offset3` / :func:`offset4` byte offsets
and :func:`load_at` / :func:`store_at`, not ``x[i, j, k]``, which wraps every negative index per axis
and re-multiplies 32-bit indices by the strides on each access (15-20 instructions a load in the
machine code); each staging slot keeps a running byte offset, advanced once a chunk.  Lane, warp and
chunk splits use shifts and masks (Warp's ``//`` on signed integers is a floor division with a sign
fix-up), and shared indices are kept provably non-negative so the tile reads carry no wrap either.

Device: written for CUDA; the same kernel runs on CPU as Warp's cooperative fibers (the launcher sets
``wp.config.enable_cpu_blocks``), slowly, so that it is tested on machines without a GPU; the CPU
fibers switch only at barriers, so a barrier missing between a write and a read by another thread
shows up there as a wrong result.  Blocks are capped at 8 warps, the size tested on both devices.
"""


from __future__ import annotations

from typing import Any

import warp as wp

from .scan_forward import WINDOW, sigmoid, softplus

__all__ = ["CHANNELS", "CHUNK", "FORWARD_SHARED_ELEMENTS", "LOG2E", "MAX_WARPS", "STATES", "block_sync", "exp2", "load_at", "load_or_zero",
           "offset3", "offset4", "shared_get4", "shared_put", "staged_element", "staged_row", "step_size", "sum_over_warps",
           "store_at", "thread_layout", "threads_per_block", "tiled_forward"]

# hand-written adjoints only (the backward kernels): no generated adjoint code
wp.set_module_options({"enable_backward": False})

#: channels per block (one per lane of a warp)
CHANNELS = wp.constant(32)
#: states each thread keeps in registers
STATES = wp.constant(4)
#: time steps per chunk (a divisor of WINDOW, the checkpoint spacing)
CHUNK = wp.constant(8)
#: most warps in a block of the tiled kernels (the launcher's ``MAX_GROUPS``): sizes their shared buffers
MAX_WARPS = wp.constant(8)
#: most state rows in a block
MAX_ROWS = wp.constant(int(MAX_WARPS) * int(STATES))
# each thread stages one B and one C value a chunk: a warp's STATES rows x CHUNK steps are its 32 lanes
assert int(STATES) * int(CHUNK) == 32
# lanes, warps, chunks and windows are split with shifts and masks (32 lanes, chunks of 8, windows of 16)
assert int(CHANNELS) == 32 and int(CHUNK) == 8 and int(WINDOW) == 16
# a thread's states at one step are read as one 4-vector (shared_get4)
assert int(STATES) == 4
#: flat sizes of the forward's shared buffers: [step, channel], [step, state row], [warp, step, channel]
CHUNK_CHANNELS = wp.constant(int(CHUNK) * int(CHANNELS))
TWO_CHUNK_CHANNELS = wp.constant(2 * int(CHUNK) * int(CHANNELS))
#: flat size of the B and C buffers, [step, state row], of both tiled kernels (a backward window; the
#: forward uses its first CHUNK steps)
STATE_ROWS = wp.constant(int(WINDOW) * int(MAX_ROWS))
WARP_CHUNK_CHANNELS = wp.constant(int(MAX_WARPS) * int(CHUNK) * int(CHANNELS))
#: shared-memory elements per block of :data:`tiled_forward` (the sum of its ``wp.tile_zeros`` buffers, checked
#: against its source by a test): dt, u and z (double-buffered), B, C, the per-warp sums
FORWARD_SHARED_ELEMENTS = (int(CHUNK_CHANNELS) + 2 * int(TWO_CHUNK_CHANNELS) + 2 * int(STATE_ROWS)
                           + int(WARP_CHUNK_CHANNELS))
#: ``log2(e)``: ``exp(x) = exp2(x * LOG2E)``
LOG2E = 1.4426950408889634


@wp.func_native("return exp2f(x);")
def exp2(x: wp.float32) -> wp.float32:
    """``2**x`` (one ``MUFU.EX2`` under ``fast_math`` on CUDA)."""
    ...


@wp.func_native("return exp2(x);")
def exp2(x: wp.float64) -> wp.float64:  # noqa: F811 (float64 overload)
    """``2**x`` in double precision."""
    ...


@wp.func
def step_size(x: Any, use_softplus: int):
    """``softplus(x)`` when asked, else ``x`` (the effective step from ``delta + bias``)."""
    if use_softplus != 0:
        return softplus(x)
    return x


@wp.func
def gated(y: Any, z: Any):
    """``y * silu(z)``."""
    return y * z * sigmoid(z)


@wp.func_native("return WP_TILE_BLOCK_DIM;")
def threads_per_block() -> int:
    """Threads of the block, a compile-time constant of the module (``wp.block_dim()`` reads ``blockDim.x``)."""
    ...


@wp.func_native("WP_TILE_SYNC();")
def block_sync():
    """Barrier over the block (``__syncthreads`` on CUDA; a fiber switch on CPU)."""
    ...


@wp.func_native("t.data.ptr[i] = v;")
def shared_put(t: Any, i: int, v: wp.float32):
    """``t[i] = v`` into a 1-D shared tile **without** the block barrier that Warp's ``t[i] = v`` issues.

    (Warp synchronises the block after every element store into a shared tile: in a loop that is
    a ``__syncthreads`` per store, 14 a chunk in the previous forward.)  The kernels place their own
    :func:`block_sync` between the phases that write and read a buffer.
    """
    ...


@wp.func_native("t.data.ptr[i] = v;")
def shared_put(t: Any, i: int, v: wp.float64):  # noqa: F811 (float64 overload)
    """Float64 overload of :func:`shared_put`."""
    ...


# Global memory through byte offsets: Warp's ``x[i, j, k]`` wraps every negative index (a compare and an add
# per axis) and multiplies 32-bit indices by the strides on each access; the kernels' indices are never
# negative, and a slot's offset along the sequence is its offset at t = 0 plus t times the time stride.
_OFFSET3 = "return wp::int64(i) * x.strides[0] + wp::int64(j) * x.strides[1] + wp::int64(k) * x.strides[2];"
_OFFSET4 = ("return wp::int64(i) * x.strides[0] + wp::int64(j) * x.strides[1] + wp::int64(k) * x.strides[2]"
            " + wp::int64(l) * x.strides[3];")
_LOAD_AT = "return *wp::data_at_byte_offset(x, offset);"


@wp.func_native(_OFFSET3)
def offset3(x: wp.array3d(dtype=wp.float32), i: int, j: int, k: int) -> wp.int64:
    """Byte offset of ``x[i, j, k]`` (indices ``>= 0``; no wrap), as a 64-bit integer."""
    ...


@wp.func_native(_OFFSET3)
def offset3(x: wp.array3d(dtype=wp.float64), i: int, j: int, k: int) -> wp.int64:  # noqa: F811 (float64 overload)
    """Float64 overload of :func:`offset3`."""
    ...


@wp.func_native(_OFFSET4)
def offset4(x: wp.array4d(dtype=wp.float32), i: int, j: int, k: int, l: int) -> wp.int64:  # noqa: E741
    """Byte offset of ``x[i, j, k, l]`` (indices ``>= 0``; no wrap)."""
    ...


@wp.func_native(_OFFSET4)
def offset4(x: wp.array4d(dtype=wp.float64), i: int, j: int, k: int, l: int) -> wp.int64:  # noqa: E741, F811
    """Float64 overload of :func:`offset4`."""
    ...


@wp.func_native(_LOAD_AT)
def load_at(x: wp.array3d(dtype=wp.float32), offset: wp.int64) -> wp.float32:
    """The element of ``x`` at byte ``offset`` (from :func:`offset3`)."""
    ...


@wp.func_native(_LOAD_AT)
def load_at(x: wp.array3d(dtype=wp.float64), offset: wp.int64) -> wp.float64:  # noqa: F811 (float64 overload)
    """Float64 overload of :func:`load_at`."""
    ...


@wp.func_native(_LOAD_AT)
def load_at(x: wp.array4d(dtype=wp.float32), offset: wp.int64) -> wp.float32:  # noqa: F811 (4-D overload)
    """4-D overload of :func:`load_at` (from :func:`offset4`)."""
    ...


@wp.func_native(_LOAD_AT)
def load_at(x: wp.array4d(dtype=wp.float64), offset: wp.int64) -> wp.float64:  # noqa: F811
    """4-D float64 overload of :func:`load_at`."""
    ...


@wp.func_native("*wp::data_at_byte_offset(x, offset) = v;")
def store_at(x: Any, offset: wp.int64, v: Any):
    """``x`` at byte ``offset`` = ``v`` (from :func:`offset3` / :func:`offset4`)."""
    ...


_LOAD_CG = """
#if defined(__CUDA_ARCH__)
    return __ldcg(wp::data_at_byte_offset(x, offset));  // from L2: written by other blocks during this launch
#else
    return *wp::data_at_byte_offset(x, offset);
#endif
"""


@wp.func_native(_LOAD_CG)
def load_cg(x: wp.array4d(dtype=wp.float32), offset: wp.int64) -> wp.float32:
    """The element of ``x`` at byte ``offset``, read past the SM's L1 (values other blocks wrote in this launch)."""
    ...


@wp.func_native(_LOAD_CG)
def load_cg(x: wp.array4d(dtype=wp.float64), offset: wp.int64) -> wp.float64:  # noqa: F811 (float64 overload)
    """Float64 overload of :func:`load_cg`."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    __threadfence();
#endif
""")
def thread_fence():
    """``__threadfence()``: this thread's global writes are seen by the whole device before its later ones (the
    CPU's fibers of a block run in turn: nothing to order)."""
    ...


@wp.func_native("t.data.ptr[i] = v;")
def shared_put_int(t: Any, i: int, v: int):
    """``t[i] = v`` into a 1-D shared ``int`` tile without a block barrier (like :func:`shared_put`)."""
    ...


@wp.func
def last_to_arrive(arrivals: wp.array2d(dtype=wp.int32), b: int, dtile: int, lane: int, ticket: Any, blocks: int):
    """Whether this block is the last of the ``blocks`` state blocks of ``(b, dtile)`` to get here, called by every
    thread of the block once its partial sums are written (``arrivals`` zeroed before the launch; ``ticket`` a
    shared ``int`` tile of 1).  The writes of every block that arrived before are then visible to this one: each
    thread fences before lane 0 takes the block's ticket (an atomic add), and the last block fences again before
    it reads (the threadfence-reduction pattern; the sums are then added in a fixed order: deterministic)."""
    thread_fence()
    block_sync()
    if lane == 0:
        shared_put_int(ticket, 0, wp.atomic_add(arrivals, b, dtile, 1))
    block_sync()
    last = ticket[0] == blocks - 1
    if last:
        thread_fence()
    return last


_GET4 = """
#if defined(__CUDA_ARCH__)
    const {vec}* p = reinterpret_cast<const {vec}*>(t.data.ptr + i);  // {n} x 128-bit shared load
    {loads}
#else
    const wp::{T}* p = t.data.ptr + i;
    return wp::vec_t<4, wp::{T}>(p[0], p[1], p[2], p[3]);
#endif
"""
_GET4_F32 = _GET4.format(vec="float4", n=1, T="float32", loads="const float4 v = p[0]; return wp::vec_t<4, wp::float32>(v.x, v.y, v.z, v.w);")
_GET4_F64 = _GET4.format(vec="double2", n=2, T="float64",
                         loads="const double2 v0 = p[0], v1 = p[1]; return wp::vec_t<4, wp::float64>(v0.x, v0.y, v1.x, v1.y);")


# (a native function with a generic tile argument cannot declare a return type: these overloads are
# concrete, on the B/C buffers' shape STATE_ROWS)
@wp.func_native(_GET4_F32)
def shared_get4(t: wp.tile(dtype=wp.float32, shape=(int(STATE_ROWS),)), i: int) -> wp.vec4f:
    """``t[i : i + 4]`` of a B/C buffer as one 128-bit load (``i`` a multiple of 4): a thread's 4 states at a step."""
    ...


@wp.func_native(_GET4_F64)
def shared_get4(t: wp.tile(dtype=wp.float64, shape=(int(STATE_ROWS),)), i: int) -> wp.vec4d:  # noqa: F811
    """Float64 overload of :func:`shared_get4` (two 128-bit loads)."""
    ...


@wp.func
def thread_layout(lane: int, dtile: int, sblock: int, n_dim: int):
    """Where thread ``lane`` of a tiled block works: ``(c, g, d, dc, n0, groups)``.

    ``c`` its lane in the warp (channel ``d = dtile * CHANNELS + c``; ``dc`` clamped to the last
    channel, so that lanes past it compute a copy and store nothing), ``g`` its warp (state group),
    ``n0`` its first state, ``groups`` the warps of the block.
    """
    # shifts and masks, not // and %: Warp's // rounds toward minus infinity, a sign fix-up per use
    groups = threads_per_block() >> 5
    c = lane & (CHANNELS - 1)
    g = lane >> 5
    d = dtile * CHANNELS + c
    return c, g, d, wp.min(d, n_dim - 1), sblock * groups * STATES + g * STATES, groups


@wp.func
def load_or_zero(x: wp.array(dtype=Any), i: int):
    """``x[i]``, or 0 when ``x`` is empty (an optional input not given)."""
    if x.shape[0] > 0:
        return x[i]
    return x.dtype(0.0)


@wp.func
def sum_over_warps(red: Any, row: int, groups: int, warp_stride: int, zero: Any):
    """``sum_w red[w * warp_stride + row]`` over the block's ``groups`` warps: a row of per-warp shared sums
    (the loop unrolls over :data:`MAX_WARPS`; ``groups`` is a constant of the compiled module)."""
    s = zero
    for w in range(MAX_WARPS):
        if w < groups:
            s += red[w * warp_stride + row]
    return s


@wp.func
def staged_row(j: int, g: int, groups: int, rows: int):
    """Row ``g + j * groups`` of a chunk of ``rows`` steps that warp ``g`` stages (and later finishes), or -1."""
    i = g + j * groups
    if j * groups < rows and i < rows:
        return i
    return -1


@wp.func
def staged_element(j: int, lane: int, g: int, c: int, groups: int, rows: int, time_contiguous: int):
    """Slot ``j`` of thread ``lane`` in the staging of a ``rows x CHANNELS`` tile: ``(row, channel)``, row -1 if none.

    Both layouts of a ``(batch, L, dim)`` sequence read whole sectors: with channels contiguous in
    memory (``time_contiguous == 0``) the lanes of warp ``g`` take the 32 channels of rows ``g, g +
    groups, ...``; with time contiguous (a ``(batch, dim, L)`` tensor seen as ``(batch, L, dim)``)
    consecutive lanes take consecutive steps of one channel (``rows`` steps, then the next channel).
    ``rows`` is :data:`CHUNK` (the time-contiguous split is a shift by 3).
    """
    if time_contiguous == 0:
        return staged_row(j, g, groups, rows), c
    e = lane + j * groups * CHANNELS
    if j * groups * CHANNELS < rows * CHANNELS and e < rows * CHANNELS:
        ch = e >> 3  # e // CHUNK, rows == CHUNK
        return e & (CHUNK - 1), ch
    return -1, 0


# a module of its own: it is compiled per block size (the unrolled staging depends on it) and with fast_math
@wp.kernel(module="unique", enable_backward=False, module_options={"fast_math": True}, cuda_max_registers=128)
def tiled_forward(
    u: wp.array3d(dtype=Any),  # (B, L, D)
    delta: wp.array3d(dtype=Any),  # (B, L, D) raw step before bias / softplus
    A: wp.array2d(dtype=Any),  # (D, N)
    Bm: wp.array3d(dtype=Any),  # (B, N, L)
    Cm: wp.array3d(dtype=Any),  # (B, N, L)
    D: wp.array(dtype=Any),  # (D,) or empty (0)
    z: wp.array3d(dtype=Any),  # (B, L, D) or empty
    has_z: int,
    delta_bias: wp.array(dtype=Any),  # (D,) or empty (0)
    use_softplus: int,
    u_tc: int,  # 1: u's time axis is contiguous in memory (a (B, D, L) tensor): staged along time
    delta_tc: int,
    z_tc: int,
    direct: int,  # 1: one state block holds all states: write y (and y_pre); 0: write y_part
    y: wp.array3d(dtype=Any),  # (B, L, D) out when direct
    y_pre: wp.array3d(dtype=Any),  # (B, L, D) out when direct and want_pre: y before the gate
    want_pre: int,
    y_part: wp.array4d(dtype=Any),  # (state_blocks, B, L, D) out when not direct: sum over the block's states of C h
    last_state: wp.array3d(dtype=Any),  # (B, D, N) out when want_last
    want_last: int,
    h_ckpt: wp.array4d(dtype=Any),  # (B, nW, N, D) out when want_ckpt: state before each window
    want_ckpt: int,
):
    """One block per (b, 32 channels, state block); thread (g, c) holds STATES states of channel c.

    Software-pipelined: the global loads of chunk ``j + 1`` are issued into registers right after
    chunk ``j`` is staged in shared memory, so they are in flight while its steps run; two block
    barriers a chunk (after staging, before the sum over the warps).
    """
    b, dtile, sblock, lane = wp.tid()
    L = u.shape[1]
    n_dim = u.shape[2]
    N = A.shape[1]
    c, g, d, dc, n0, groups = thread_layout(lane, dtile, sblock, n_dim)
    zero = u.dtype(0.0)
    # the B/C element this thread stages each chunk: state row (c // CHUNK) of its warp, step c % CHUNK
    kb = c >> 3  # c // CHUNK
    ib = c & (CHUNK - 1)
    nb = n0 + kb
    nbc = wp.min(nb, N - 1)
    a = wp.vector(dtype=u.dtype, length=STATES)  # A * log2(e)
    h = wp.vector(dtype=u.dtype, length=STATES)
    for k in range(STATES):
        if n0 + k < N:
            a[k] = A[dc, n0 + k] * u.dtype(LOG2E)
    skip = load_or_zero(D, dc)
    d0 = dtile * CHANNELS
    # shared buffers, flat: [step, channel] (dt; u and z double-buffered by chunk parity: the finish of
    # chunk j reads them while a faster warp stages chunk j + 1), [step, state row] (B, C: a thread's 4
    # states are one 128-bit load), [warp, step, channel] (per-warp sums of C h)
    sdt = wp.tile_zeros(shape=(CHUNK_CHANNELS,), dtype=u.dtype, storage="shared")
    su = wp.tile_zeros(shape=(TWO_CHUNK_CHANNELS,), dtype=u.dtype, storage="shared")
    sz = wp.tile_zeros(shape=(TWO_CHUNK_CHANNELS,), dtype=u.dtype, storage="shared")
    sB = wp.tile_zeros(shape=(STATE_ROWS,), dtype=u.dtype, storage="shared")
    sC = wp.tile_zeros(shape=(STATE_ROWS,), dtype=u.dtype, storage="shared")
    red = wp.tile_zeros(shape=(WARP_CHUNK_CHANNELS,), dtype=u.dtype, storage="shared")
    # registers: the raw inputs of the next chunk (prefetched); slot j of each array is its own
    # (row, channel) (staged_element: the arrays' layouts may differ)
    rd = wp.vector(dtype=u.dtype, length=CHUNK)
    ru = wp.vector(dtype=u.dtype, length=CHUNK)
    rz = wp.vector(dtype=u.dtype, length=CHUNK)
    rb = zero
    rc = zero
    # the delta_bias of each staging slot's channel (the slots' channels do not change along the sequence)
    sbias = wp.vector(dtype=u.dtype, length=CHUNK)
    # byte offsets of each staging slot, and of this thread's B / C element, in the chunk being prefetched
    # (advanced by a chunk's byte stride each chunk: one 64-bit add, no multiply, no reload of a stride)
    chunk_d = offset3(delta, 0, CHUNK, 0)
    chunk_u = offset3(u, 0, CHUNK, 0)
    chunk_z = offset3(z, 0, CHUNK, 0)
    chunk_b = offset3(Bm, 0, 0, CHUNK)
    chunk_c = offset3(Cm, 0, 0, CHUNK)
    od = wp.vector(dtype=wp.int64, length=CHUNK)
    ou = wp.vector(dtype=wp.int64, length=CHUNK)
    oz = wp.vector(dtype=wp.int64, length=CHUNK)
    for j in range(CHUNK):
        i, ch = staged_element(j, lane, g, c, groups, CHUNK, delta_tc)
        if i >= 0:
            sbias[j] = load_or_zero(delta_bias, wp.min(d0 + ch, n_dim - 1))
            od[j] = offset3(delta, b, i, wp.min(d0 + ch, n_dim - 1)) - chunk_d  # at t = -CHUNK: the first pass adds it
        i, ch = staged_element(j, lane, g, c, groups, CHUNK, u_tc)
        if i >= 0:
            ou[j] = offset3(u, b, i, wp.min(d0 + ch, n_dim - 1)) - chunk_u
        i, ch = staged_element(j, lane, g, c, groups, CHUNK, z_tc)
        if i >= 0 and has_z != 0:
            oz[j] = offset3(z, b, i, wp.min(d0 + ch, n_dim - 1)) - chunk_z
    ob = offset3(Bm, b, nbc, ib) - chunk_b
    oc = offset3(Cm, b, nbc, ib) - chunk_c
    # outputs: this thread's channel at t = 0 (y, y_pre; partial sums), its first checkpointed state
    step_y = offset3(y, 0, 1, 0)
    oy = offset3(y, b, 0, dc)
    step_pre = offset3(y_pre, 0, 1, 0)
    opre = offset3(y_pre, b, 0, dc)
    step_part = offset4(y_part, 0, 0, 1, 0)
    opart = offset4(y_part, sblock, b, 0, dc)
    window_ck = offset4(h_ckpt, 0, 1, 0, 0)
    state_ck = offset4(h_ckpt, 0, 0, 1, 0)
    ock = offset4(h_ckpt, b, 0, n0, dc)
    for t0 in range(-CHUNK, L, CHUNK):  # the first pass only prefetches chunk 0
        if t0 >= 0:
            if want_ckpt != 0 and d < n_dim and (t0 & (WINDOW - 1)) == 0:
                for k in range(STATES):
                    if n0 + k < N:
                        store_at(h_ckpt, ock + wp.int64(k) * state_ck, h[k])
                ock = ock + window_ck
            # stage chunk t0: dt = softplus(delta + bias) (0 past L: those steps leave h unchanged), u, z, B, C
            half = ((t0 >> 3) & 1) * CHUNK_CHANNELS
            for j in range(CHUNK):
                i, ch = staged_element(j, lane, g, c, groups, CHUNK, delta_tc)
                if i >= 0:
                    dtv = zero
                    if t0 + i < L:
                        dtv = step_size(rd[j] + sbias[j], use_softplus)
                    shared_put(sdt, i * CHANNELS + ch, dtv)
                i, ch = staged_element(j, lane, g, c, groups, CHUNK, u_tc)
                if i >= 0:
                    shared_put(su, half + i * CHANNELS + ch, ru[j])
                if has_z != 0:
                    i, ch = staged_element(j, lane, g, c, groups, CHUNK, z_tc)
                    if i >= 0:
                        shared_put(sz, half + i * CHANNELS + ch, rz[j])
            shared_put(sB, ib * MAX_ROWS + g * STATES + kb, rb)
            shared_put(sC, ib * MAX_ROWS + g * STATES + kb, rc)
            block_sync()
        # prefetch chunk t0 + CHUNK: in flight during the steps below
        t1 = t0 + CHUNK
        for j in range(CHUNK):
            i, ch = staged_element(j, lane, g, c, groups, CHUNK, delta_tc)
            if i >= 0:
                od[j] = od[j] + chunk_d
                if t1 + i < L:
                    rd[j] = load_at(delta, od[j])
            i, ch = staged_element(j, lane, g, c, groups, CHUNK, u_tc)
            if i >= 0:
                ou[j] = ou[j] + chunk_u
                if t1 + i < L:
                    ru[j] = load_at(u, ou[j])
            if has_z != 0:
                i, ch = staged_element(j, lane, g, c, groups, CHUNK, z_tc)
                if i >= 0:
                    oz[j] = oz[j] + chunk_z
                    if t1 + i < L:
                        rz[j] = load_at(z, oz[j])
        ob = ob + chunk_b
        oc = oc + chunk_c
        rb = zero
        rc = zero
        if nb < N and t1 + ib < L:
            rb = load_at(Bm, ob)
            rc = load_at(Cm, oc)
        if t0 >= 0:
            half = ((t0 >> 3) & 1) * CHUNK_CHANNELS
            for i in range(CHUNK):
                dtv = sdt[i * CHANNELS + c]
                duv = dtv * su[half + i * CHANNELS + c]
                bv = shared_get4(sB, i * MAX_ROWS + g * STATES)
                cv = shared_get4(sC, i * MAX_ROWS + g * STATES)
                s = zero
                for k in range(STATES):
                    hk = exp2(dtv * a[k]) * h[k] + duv * bv[k]
                    h[k] = hk
                    s += cv[k] * hk
                shared_put(red, (g * CHUNK + i) * CHANNELS + c, s)
            block_sync()
            # rows g, g + groups, ... of the chunk: sum over the warps, skip term, gate, one store each
            for j in range(CHUNK):
                i = staged_row(j, g, groups, CHUNK)
                if i >= 0 and t0 + i < L and d < n_dim:
                    # (i & 7 == i here: the mask shows the compiler the shared indices are >= 0, which drops
                    # the negative-index wrap Warp emits on every tile read)
                    row = (i & (CHUNK - 1)) * CHANNELS + c
                    s = sum_over_warps(red, row, groups, CHUNK_CHANNELS, zero)
                    if direct != 0:
                        yv = s + skip * su[half + row]
                        if want_pre != 0:
                            store_at(y_pre, opre + wp.int64(t0 + i) * step_pre, yv)
                        if has_z != 0:
                            yv = gated(yv, sz[half + row])
                        store_at(y, oy + wp.int64(t0 + i) * step_y, yv)
                    else:
                        store_at(y_part, opart + wp.int64(t0 + i) * step_part, s)
    if want_last != 0 and d < n_dim:
        for k in range(STATES):
            if n0 + k < N:
                last_state[b, d, n0 + k] = h[k]


def _declare_overloads() -> None:
    """Both float overloads up front (each module compiles once per device and block size)."""
    for scalar in (wp.float32, wp.float64):
        a1, a2, a3, a4 = wp.array(dtype=scalar), wp.array2d(dtype=scalar), wp.array3d(dtype=scalar), wp.array4d(dtype=scalar)
        wp.overload(
            tiled_forward,
            {"u": a3, "delta": a3, "A": a2, "Bm": a3, "Cm": a3, "D": a1, "z": a3, "delta_bias": a1, "y": a3, "y_pre": a3,
             "y_part": a4, "last_state": a3, "h_ckpt": a4},
        )


_declare_overloads()
