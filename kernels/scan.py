"""Raw-Warp entry points of the selective scan (wp.arrays in, wp.arrays out; no torch).

``selective_scan_forward`` / ``selective_scan_backward`` launch the kernels of
:mod:`.scan_forward` (or the GPU-oriented ones of :mod:`.scan_gpu`, see :data:`FORWARD_IMPLS`)
and :mod:`.scan_backward` on the arrays' device and Warp's current stream.
Semantics (mamba-ssm ``selective_scan_fn``)::

    dt = softplus(delta + delta_bias)         (bias / softplus only when given / asked)
    h[t] = exp(dt[t] * A) * h[t-1] + dt[t] * B[:, t] * u[t],   h[-1] = 0
    y[t] = C[:, t] . h[t] + D * u[t];   y *= silu(z)   (when z is given)

Shapes (note the **time-major** sequences, unlike the torch API): ``u, delta, z, y: (batch, L, dim)``,
``A: (dim, N)``, ``B, C: (batch, N, L)``, ``D, delta_bias: (dim,)``, ``last_state: (batch, dim, N)``;
float32 or float64, contiguous.  Time-major puts consecutive channels at consecutive addresses,
which is what the kernels' thread layout reads in one line per warp.
Temporaries come from ``wp.empty`` on the current stream and are released on return.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

import warp as wp

from .scan_backward import backward_prepare, reduce_over_channels, reduce_over_states, sum_parts, window_carries
from .scan_backward_lane import lane_backward, lane_backward_finish
from .scan_forward import STATE_GROUP, WINDOW, chunk_carry_forward, chunk_combine, delta_prepare, scan_finish, scan_output
from .scan_gpu import (
    PACK_CHANNELS,
    PACK_MAX_STATES,
    lanes_for_states,
    lanes_forward,
    packed_forward,
    swap_last_axes,
    transpose_2d,
)
from .tape_utils import accumulate_into, active_tape

__all__ = [
    "BACKWARD_IMPLS",
    "FORWARD_IMPLS",
    "checkpoint_shape",
    "choose_backward_impl",
    "choose_chunk_len",
    "choose_forward_impl",
    "default_channel_parts",
    "selective_scan_forward",
    "selective_scan_backward",
    "STATE_GROUP",
    "WINDOW",
]

#: forward variants: "chunked" (:mod:`.scan_forward`, CPU and CUDA); "lanes" (:mod:`.scan_gpu`,
#: one block per (batch, channel) with the states across the block's threads) and "lanes_packed"
#: (8 channels x 4 lanes per warp, for N <= 32), both written for CUDA
FORWARD_IMPLS = ("chunked", "lanes", "lanes_packed")
#: backward variants: "windows" (the checkpointed window kernels of :mod:`.scan_backward`, parallel
#: over time; ``A`` and ``dA`` read/accumulated as (dim, N)), "windows_at" (the same kernels with
#: ``A``/``dA`` in a state-major (N, dim) copy, so a warp's loads of ``A`` and atomic adds to ``dA``
#: are coalesced) and "lane" (:mod:`.scan_backward_lane`: one reverse sweep per lane group, each
#: decay evaluated once, atomics into dB/dC: the CPU schedule)
BACKWARD_IMPLS = ("windows", "windows_at", "lane")

#: shortest time chunk the launcher will use (shorter chunks cost more in carries than they gain)
MIN_CHUNK = 32
#: resident threads per SM assumed when sizing the grid (Hopper/Ampere: 2048)
THREADS_PER_SM = 2048


def _launch(kernel, **kwargs) -> None:
    """``wp.launch`` never recorded on a tape: these kernels' adjoints are the explicit backward
    (:func:`selective_scan_forward` records that one itself when a tape is active)."""
    wp.launch(kernel, record_tape=False, **kwargs)


def _launch_tiled(kernel, **kwargs) -> None:
    wp.launch_tiled(kernel, record_tape=False, **kwargs)


def choose_chunk_len(batch: int, dim: int, n_state: int, length: int, device) -> int:
    """Time-chunk length for the forward: ``length`` (one pass per lane) unless that leaves a GPU idle.

    On CPU (Warp runs a launch on one thread) chunking only adds work, so the whole sequence is
    one chunk.  On CUDA the (batch, dim, state-group) lanes are split into time chunks until
    there are about as many threads as the GPU holds resident (``sm_count * 2048``), never
    chunks shorter than ``MIN_CHUNK``.
    """
    dev = wp.get_device(device)
    if not dev.is_cuda:
        return max(length, 1)
    lanes = batch * dim * -(-n_state // STATE_GROUP)
    target = int(getattr(dev, "sm_count", 132) or 132) * THREADS_PER_SM
    n_chunks = max(1, min(-(-target // max(lanes, 1)), length // MIN_CHUNK))
    return max(1, -(-length // n_chunks))


def checkpoint_shape(batch: int, length: int, n_state: int, dim: int) -> tuple[int, int, int, int]:
    """Shape of ``h_ckpt``, the state before every ``WINDOW``-step window: ``(batch, ceil(L / WINDOW), N, dim)``."""
    return (batch, -(-length // WINDOW), n_state, dim)


def _check_checkpoints(h_ckpt: wp.array | None, u: wp.array, A: wp.array) -> None:
    if h_ckpt is not None:
        batch, length, dim = u.shape
        expected = checkpoint_shape(batch, length, A.shape[1], dim)
        if tuple(h_ckpt.shape) != expected:
            raise ValueError(f"h_ckpt: expected shape {expected}, got {tuple(h_ckpt.shape)}")


def choose_backward_impl(device) -> str:
    """The backward variant used when none is forced: ``"lane"`` on CPU, ``"windows"`` on CUDA.

    On CPU (one thread per launch) the single reverse sweep does the least work (its backward
    took 2.3x less time than the windows schedule's at (2, 64, 256, 80) on a 2-core EPYC: the
    windows recompute every window once for each of their two reductions); on a GPU its atomics
    into ``dB``/``dC`` contend across all channels, so the windows schedule is used.
    """
    return "lane" if wp.get_device(device).is_cpu else "windows"


def choose_forward_impl(batch: int, dim: int, n_state: int, length: int, device) -> str:
    """The forward variant used when none is forced: ``"chunked"`` everywhere for now.

    ``"lanes"`` is never chosen automatically on CPU (there it runs as slow cooperative fibers,
    for testing); on CUDA it stays opt-in until ``egoflow-warp bench scan`` has measured it
    against ``"chunked"`` on the target GPU.
    """
    return "chunked"


@contextlib.contextmanager
def _cpu_blocks(device) -> Iterator[None]:
    """Let a CPU launch run ``block_dim > 1`` lanes (Warp's cooperative fibers) inside the block."""
    if not wp.get_device(device).is_cpu:
        yield
        return
    previous = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = True
    try:
        yield
    finally:
        wp.config.enable_cpu_blocks = previous


def default_channel_parts(batch: int, dim: int, n_state: int, n_win: int, device) -> int:
    """How many interleaved slices of the channels the dB/dC reduction uses (1 on CPU).

    Slice ``p`` of :data:`~.scan_backward.reduce_over_channels` sums channels ``p, p + P, ...``;
    slices are summed afterwards (deterministically) by :data:`~.scan_backward.sum_parts`.
    On CUDA a multiple of 32 (a warp reads 32 consecutive channels), enough to fill the GPU,
    each slice still summing >= 16 channels when ``dim`` allows.
    """
    dev = wp.get_device(device)
    if not dev.is_cuda:
        return 1
    if dim <= 32:
        return dim
    target = int(getattr(dev, "sm_count", 132) or 132) * THREADS_PER_SM
    warps_wanted = -(-target // max(batch * n_win * n_state * 32, 1))
    return max(32, min(32 * warps_wanted, (dim // 16) // 32 * 32))


def _empty_like_dims(ndim: int, dtype, device) -> wp.array:
    return wp.empty((0,) * ndim, dtype=dtype, device=device)


def _or_empty(a: wp.array | None, ndim: int, dtype, device) -> tuple[wp.array, int]:
    return (a, 1) if a is not None else (_empty_like_dims(ndim, dtype, device), 0)


def selective_scan_forward(
    u: wp.array,
    delta: wp.array,
    A: wp.array,
    B: wp.array,
    C: wp.array,
    y: wp.array,
    *,
    D: wp.array | None = None,
    z: wp.array | None = None,
    delta_bias: wp.array | None = None,
    delta_softplus: bool = False,
    dt: wp.array | None = None,
    y_pre: wp.array | None = None,
    last_state: wp.array | None = None,
    h_ckpt: wp.array | None = None,
    chunk_len: int | None = None,
    impl: str | None = None,
    backward_impl: str | None = None,
    tape: wp.Tape | None = None,
) -> None:
    """Forward scan into ``y`` (B, L, D).

    Optional outputs: ``dt`` (B, L, D) the effective step (kept for the backward), ``y_pre``
    (B, L, D) the output before the ``silu(z)`` gate (needed by the backward when ``z`` is
    given), ``last_state`` (B, D, N) the final ``h``, ``h_ckpt`` (B, ceil(L / WINDOW), N, D) the
    state before every ``WINDOW``-step window (lets :func:`selective_scan_backward` skip
    recomputing it; 1/16 of all the states).  ``chunk_len`` forces the time-chunk
    length of the ``"chunked"`` variant (``>= L``: one pass per lane group, no carries); default
    :func:`choose_chunk_len`.  ``impl`` forces a variant of :data:`FORWARD_IMPLS` (default
    :func:`choose_forward_impl`); both give the same outputs up to float rounding.

    Tape: when a ``wp.Tape`` is active (``with wp.Tape() as tape:`` or ``tape=``) and an input
    has ``requires_grad``, the call records :func:`selective_scan_backward` (variant
    ``backward_impl``) on it: ``tape.backward(...)`` then reads ``y.grad`` (and
    ``last_state.grad`` when ``last_state`` requires grad) and *adds* dL/d input into the
    ``.grad`` of every input array that requires grad.  ``y`` (or ``last_state``) must then be
    allocated with ``requires_grad=True``; ``dt``/``y_pre`` are allocated here when not given and
    kept alive by the tape.
    """
    device, dtype = u.device, u.dtype
    batch, length, dim = u.shape
    inputs = {name: a for name, a in (("u", u), ("delta", delta), ("A", A), ("B", B), ("C", C), ("D", D), ("z", z),
                                      ("delta_bias", delta_bias)) if a is not None}
    taped = {name: a for name, a in inputs.items() if a.requires_grad}
    tape = active_tape(tape) if taped else None
    if tape is not None:
        if not (y.requires_grad or (last_state is not None and last_state.requires_grad)):
            raise ValueError("y: allocate it (or last_state) with requires_grad=True to record selective_scan_forward on a tape")
        if backward_impl is not None and backward_impl not in BACKWARD_IMPLS:
            raise ValueError(f"backward_impl: expected one of {BACKWARD_IMPLS} or None, got {backward_impl!r}")
        if dt is None:
            dt = wp.empty((batch, length, dim), dtype=dtype, device=device)
        if z is not None and y_pre is None:
            y_pre = wp.empty((batch, length, dim), dtype=dtype, device=device)
        if h_ckpt is None:
            h_ckpt = wp.empty(checkpoint_shape(batch, length, A.shape[1], dim), dtype=dtype, device=device)
    _forward(u, delta, A, B, C, y, D=D, z=z, delta_bias=delta_bias, delta_softplus=delta_softplus, dt=dt,
             y_pre=y_pre, last_state=last_state, h_ckpt=h_ckpt, chunk_len=chunk_len, impl=impl)
    if tape is None:
        return

    def backward() -> None:
        grads = {name: wp.empty(a.shape, dtype=dtype, device=device) for name, a in inputs.items()}
        dy = y.grad if y.requires_grad else wp.zeros(y.shape, dtype=dtype, device=device)
        dlast = last_state.grad if last_state is not None and last_state.requires_grad else None
        selective_scan_backward(
            dy, u, delta, dt, A, B, C, grads["u"], grads["delta"], grads["A"], grads["B"], grads["C"],
            D=D, dD=grads.get("D"), z=z, y_pre=y_pre, dz=grads.get("z"), delta_bias=delta_bias,
            ddelta_bias=grads.get("delta_bias"), delta_softplus=delta_softplus, dlast_state=dlast, impl=backward_impl,
            h_ckpt=h_ckpt,
        )
        for name, a in taped.items():
            accumulate_into(a.grad, grads[name])

    outputs = [a for a in (y, last_state) if a is not None and a.requires_grad]
    tape.record_func(backward=backward, arrays=list(taped.values()) + outputs)


def _forward(u, delta, A, B, C, y, *, D, z, delta_bias, delta_softplus, dt, y_pre, last_state, h_ckpt, chunk_len, impl) -> None:
    """The launches of :func:`selective_scan_forward` (arguments as there; nothing taped)."""
    device, dtype = u.device, u.dtype
    batch, length, dim = u.shape
    n_state = A.shape[1]
    _check_checkpoints(h_ckpt, u, A)
    ckpt, want_ckpt = _or_empty(h_ckpt, 4, dtype, device)
    if impl is None:
        impl = choose_forward_impl(batch, dim, n_state, length, device)
    if impl not in FORWARD_IMPLS:
        raise ValueError(f"impl: expected one of {FORWARD_IMPLS} or None, got {impl!r}")
    if impl in ("lanes", "lanes_packed"):
        _lanes_forward(u, delta, A, B, C, y, D=D, z=z, delta_bias=delta_bias, delta_softplus=delta_softplus,
                       dt=dt, y_pre=y_pre, last_state=last_state, ckpt=ckpt, want_ckpt=want_ckpt,
                       packed=impl == "lanes_packed")
        return
    if chunk_len is None:
        chunk_len = choose_chunk_len(batch, dim, n_state, length, device)
    chunk_len = max(1, min(int(chunk_len), length))
    n_chunks = -(-length // chunk_len)
    n_groups = -(-n_state // STATE_GROUP)

    bias, has_bias = _or_empty(delta_bias, 1, dtype, device)
    if dt is None:
        dt = wp.empty((batch, length, dim), dtype=dtype, device=device)
    _launch(delta_prepare, dim=(batch, length, dim), inputs=[delta, bias, has_bias, int(bool(delta_softplus)), dt], device=device)

    empty4 = _empty_like_dims(4, dtype, device)
    start, has_start = empty4, 0
    if n_chunks > 1:
        carry_a = wp.empty((batch, n_chunks, n_state, dim), dtype=dtype, device=device)
        start = wp.empty((batch, n_chunks, n_state, dim), dtype=dtype, device=device)
        _launch(chunk_carry_forward, dim=(batch, n_chunks - 1, n_state, dim), inputs=[u, dt, A, B, chunk_len, carry_a, start], device=device)
        _launch(
            chunk_combine, dim=(batch, n_state, dim),
            inputs=[carry_a, start, 1, empty4, 0, _empty_like_dims(3, dtype, device), 0], device=device,
        )
        has_start = 1

    y_part = wp.empty((n_groups, batch, length, dim), dtype=dtype, device=device)
    last, want_last = _or_empty(last_state, 3, dtype, device)
    _launch(
        scan_output, dim=(batch, n_groups, n_chunks, dim),
        inputs=[u, dt, A, B, C, chunk_len, start, has_start, y_part, last, want_last, ckpt, want_ckpt], device=device,
    )
    d_arr, has_D = _or_empty(D, 1, dtype, device)
    z_arr, has_z = _or_empty(z, 3, dtype, device)
    if has_z and y_pre is None:
        y_pre = wp.empty((batch, length, dim), dtype=dtype, device=device)
    pre = y_pre if has_z else _empty_like_dims(3, dtype, device)
    _launch(scan_finish, dim=(batch, length, dim), inputs=[y_part, u, d_arr, has_D, z_arr, has_z, pre, y], device=device)


def _lanes_forward(u, delta, A, B, C, y, *, D, z, delta_bias, delta_softplus, dt, y_pre, last_state, ckpt, want_ckpt,
                   packed) -> None:
    """The ``"lanes"`` / ``"lanes_packed"`` forwards (:mod:`.scan_gpu`): arguments and outputs as the chunked one."""
    device, dtype = u.device, u.dtype
    batch, length, dim = u.shape
    n_state = A.shape[1]
    if packed and n_state > PACK_MAX_STATES:
        raise ValueError(f"n_state: the lanes_packed forward handles N <= {PACK_MAX_STATES}, got {n_state}")
    lanes = 32 if packed else lanes_for_states(n_state)
    bias, has_bias = _or_empty(delta_bias, 1, dtype, device)
    if dt is None:
        dt = wp.empty((batch, length, dim), dtype=dtype, device=device)
    _launch(delta_prepare, dim=(batch, length, dim), inputs=[delta, bias, has_bias, int(bool(delta_softplus)), dt], device=device)
    Bt = wp.empty((batch, length, n_state), dtype=dtype, device=device)
    Ct = wp.empty((batch, length, n_state), dtype=dtype, device=device)
    _launch(swap_last_axes, dim=(batch, length, n_state), inputs=[B, Bt], device=device)
    _launch(swap_last_axes, dim=(batch, length, n_state), inputs=[C, Ct], device=device)
    d_arr, has_D = _or_empty(D, 1, dtype, device)
    z_arr, has_z = _or_empty(z, 3, dtype, device)
    if has_z and y_pre is None:
        y_pre = wp.empty((batch, length, dim), dtype=dtype, device=device)
    pre = y_pre if has_z else _empty_like_dims(3, dtype, device)
    last, want_last = _or_empty(last_state, 3, dtype, device)
    if packed:
        y_sum = wp.empty((1, batch, length, dim), dtype=dtype, device=device)  # sum_n C h, before D u and the gate
        with _cpu_blocks(device):
            _launch_tiled(
                packed_forward, dim=(batch, -(-dim // int(PACK_CHANNELS))), block_dim=lanes,
                inputs=[u, dt, A, Bt, Ct, y_sum.reshape((batch, length, dim)), last, want_last, ckpt, want_ckpt], device=device,
            )
        _launch(scan_finish, dim=(batch, length, dim), inputs=[y_sum, u, d_arr, has_D, z_arr, has_z, pre, y], device=device)
        return
    with _cpu_blocks(device):
        _launch_tiled(
            lanes_forward, dim=(batch, dim), block_dim=lanes,
            inputs=[u, dt, A, Bt, Ct, d_arr, has_D, z_arr, has_z, pre, y, last, want_last, ckpt, want_ckpt], device=device,
        )


def selective_scan_backward(
    dy: wp.array,
    u: wp.array,
    delta: wp.array,
    dt: wp.array,
    A: wp.array,
    B: wp.array,
    C: wp.array,
    du: wp.array,
    ddelta: wp.array,
    dA: wp.array,
    dB: wp.array,
    dC: wp.array,
    *,
    D: wp.array | None = None,
    dD: wp.array | None = None,
    z: wp.array | None = None,
    y_pre: wp.array | None = None,
    dz: wp.array | None = None,
    delta_bias: wp.array | None = None,
    ddelta_bias: wp.array | None = None,
    delta_softplus: bool = False,
    dlast_state: wp.array | None = None,
    channel_parts: int | None = None,
    impl: str | None = None,
    h_ckpt: wp.array | None = None,
) -> None:
    """Gradients of a loss through :func:`selective_scan_forward`, written into the ``d*`` arrays.

    ``impl`` picks a variant of :data:`BACKWARD_IMPLS` (default :func:`choose_backward_impl`:
    ``"lane"`` on CPU, ``"windows"`` on CUDA); all give the same gradients up to float rounding
    (their atomic adds are unordered).

    ``dy`` (B, L, D) is dL/dy (time-major like every sequence here); ``dlast_state`` (B, D, N), if
    given, dL/d last_state.  ``dt``, ``y_pre`` and ``h_ckpt`` are the forward's saved outputs
    (``y_pre`` needed when ``z`` is given; ``h_ckpt`` (B, ceil(L / WINDOW), N, D), the state
    before every window, saves recomputing it: one ``exp`` per state-step).  ``dA``, ``dD`` and
    ``ddelta_bias`` are overwritten (zeroed here, then accumulated).  ``dD`` / ``dz`` /
    ``ddelta_bias`` are required exactly when ``D`` / ``z`` / ``delta_bias`` are given.
    ``channel_parts`` forces the number of channel slices of the windows' dB/dC reduction
    (default :func:`default_channel_parts`).
    """
    device, dtype = u.device, u.dtype
    batch, length, dim = u.shape
    n_state = A.shape[1]
    ckpt_shape = checkpoint_shape(batch, length, n_state, dim)
    n_win = ckpt_shape[1]
    impl = choose_backward_impl(device) if impl is None else impl
    if impl not in BACKWARD_IMPLS:
        raise ValueError(f"impl: expected one of {BACKWARD_IMPLS} or None, got {impl!r}")
    _check_checkpoints(h_ckpt, u, A)
    e1 = _empty_like_dims(1, dtype, device)

    has_z = int(z is not None)
    g = wp.empty((batch, length, dim), dtype=dtype, device=device) if has_z else dy
    if has_z:
        _launch(backward_prepare, dim=(batch, length, dim), inputs=[dy, z, y_pre, 1, g, dz], device=device)
    q_end, has_q_end = _or_empty(dlast_state, 3, dtype, device)
    d_arr, has_D = _or_empty(D, 1, dtype, device)
    dD_arr = dD if has_D else e1
    bias, has_bias = _or_empty(delta_bias, 1, dtype, device)
    dbias_arr = ddelta_bias if has_bias else e1
    for a in (dA, dD if has_D else None, ddelta_bias if has_bias else None):
        if a is not None:
            a.zero_()
    n_groups = -(-n_state // STATE_GROUP)
    want_q = int(impl != "lane")
    q_in = wp.empty(ckpt_shape, dtype=dtype, device=device) if want_q else _empty_like_dims(4, dtype, device)
    need_h = int(h_ckpt is None)
    h_start = wp.empty(ckpt_shape, dtype=dtype, device=device) if need_h else h_ckpt
    if need_h or want_q:
        carry_a = wp.empty(ckpt_shape, dtype=dtype, device=device)
        _launch(window_carries, dim=(batch, n_groups, n_win, dim),
                inputs=[u, dt, A, B, C, g, carry_a, h_start, q_in, need_h, want_q], device=device)
        _launch(chunk_combine, dim=(batch, n_state, dim),
                inputs=[carry_a, h_start, need_h, q_in, want_q, q_end, has_q_end], device=device)
        del carry_a

    if impl == "lane":
        for a in (du, ddelta, dB, dC):
            a.zero_()
        _launch(lane_backward, dim=(batch, n_groups, dim),
                inputs=[u, dt, A, B, C, g, h_start, q_end, has_q_end, du, ddelta, dA, dB, dC], device=device)
        _launch(lane_backward_finish, dim=(batch, dim),
                inputs=[u, delta, g, d_arr, has_D, bias, has_bias, int(bool(delta_softplus)), du, ddelta, dD_arr, dbias_arr],
                device=device)
        return

    a_transposed = int(impl == "windows_at")
    A_used, dA_used = A, dA
    if a_transposed:
        A_used = wp.empty((n_state, dim), dtype=dtype, device=device)
        dA_used = wp.zeros((n_state, dim), dtype=dtype, device=device)
        _launch(transpose_2d, dim=(n_state, dim), inputs=[A, A_used], device=device)
    _launch(
        reduce_over_states, dim=(batch, n_win, dim),
        inputs=[u, delta, dt, A_used, a_transposed, B, C, d_arr, has_D, bias, has_bias, int(bool(delta_softplus)), g,
                h_start, q_in, du, ddelta, dA_used, dD_arr, dbias_arr],
        device=device,
    )
    if channel_parts is None:
        channel_parts = default_channel_parts(batch, dim, n_state, n_win, device)
    n_parts = max(1, min(int(channel_parts), dim))
    if n_parts == 1:
        dB_part, dC_part = dB.reshape((batch, n_state, length, 1)), dC.reshape((batch, n_state, length, 1))
    else:
        dB_part = wp.empty((batch, n_state, length, n_parts), dtype=dtype, device=device)
        dC_part = wp.empty((batch, n_state, length, n_parts), dtype=dtype, device=device)
    _launch(
        reduce_over_channels, dim=(batch, n_win, n_state, n_parts),
        inputs=[u, dt, A_used, a_transposed, B, C, g, h_start, q_in, dB_part, dC_part], device=device,
    )
    if n_parts > 1:
        _launch(sum_parts, dim=(batch, n_state, length), inputs=[dB_part, dC_part, dB, dC], device=device)
    if a_transposed:
        _launch(transpose_2d, dim=(dim, n_state), inputs=[dA_used, dA], device=device)
