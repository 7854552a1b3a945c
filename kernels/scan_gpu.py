"""GPU-oriented forwards of the selective scan: the states of a channel across a block's threads.

Same recurrence and output as :mod:`.scan_forward` (see there), different parallel layout.
``"lanes"`` (:data:`lanes_forward`, any N up to 8192):

* :data:`lanes_forward` is launched with ``wp.launch_tiled(dim=(batch, dim), block_dim=LANES)``:
  the ``LANES`` threads of a block share one ``(b, d)`` and split its ``N`` states, lane ``j``
  owning states ``n = j, j + LANES, ...`` (at most :data:`LANE_STATES`, kept in registers).
  Consecutive lanes hold consecutive states, so each step's ``B[b, t, n]`` / ``C[b, t, n]``
  loads (of the **state-major-last** copies ``(batch, L, N)`` made by :data:`swap_last_axes`)
  are one coalesced line per warp, while ``u``/``dt``/``z`` of ``(b, t, d)`` are per-block
  broadcasts.
* The sum over states of ``C . h`` is a block reduction (``wp.tile_sum`` of one value per lane)
  at every step, so no ``(n_groups, batch, L, dim)`` partial buffer is written or re-read, and the
  ``D u`` skip term and ``silu(z)`` gate are applied in the same kernel.
* One pass over all ``L`` steps per block, no time chunks: the grid has ``batch * dim`` blocks,
  which fills a GPU for EgoFlow's shapes (32 x 1536 blocks of 32 threads at N = 256).

``"lanes_packed"`` (:data:`packed_forward`, N <= 32, e.g. Mamba's default N = 16): with one
channel per warp, half or more of the lanes would idle, so a one-warp block holds
:data:`PACK_CHANNELS` = 8 channels x :data:`PACK_LANES` = 4 lanes (lane ``j`` of a channel owns
states ``j, j + 4, ...``); the per-channel sums are one segmented tile reduction per step, stored
as 8 consecutive channels of a ``(batch, L, dim)`` buffer that :data:`~.scan_forward.scan_finish`
turns into ``y`` (skip term, gate).

Helpers: :data:`swap_last_axes` ((B, N, L) -> (B, L, N) for ``B``/``C``) and :data:`transpose_2d`
(``A``/``dA`` between (dim, N) and (N, dim), for the ``"windows_at"`` backward).

Device: written for CUDA.  On CPU Warp runs a block's lanes as cooperative fibers only while
``wp.config.enable_cpu_blocks`` is set (the launcher in :mod:`.scan` sets it around the launch);
that path is slow and exists so the identical kernels can be checked against the reference on a
machine without a GPU.  The automatic choice never picks these variants on CPU.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .scan_forward import WINDOW, sigmoid

__all__ = [
    "LANE_STATES",
    "PACK_CHANNELS",
    "PACK_LANES",
    "PACK_MAX_STATES",
    "WARP_LANES",
    "lanes_for_states",
    "lanes_forward",
    "packed_forward",
    "swap_last_axes",
    "transpose_2d",
]

# hand-written adjoints only (the backward of .scan_backward): no generated adjoint code
wp.set_module_options({"enable_backward": False})

#: states one lane keeps in registers (unrolled loop); ``lanes * LANE_STATES >= N`` is required
LANE_STATES = wp.constant(8)
#: lanes per block are a multiple of the CUDA warp width
WARP_LANES = 32
#: the largest block Warp (and CUDA) launch
MAX_LANES = 1024
#: :data:`packed_forward` (small N): lanes per channel and channels per one-warp block
PACK_LANES = wp.constant(4)
PACK_CHANNELS = wp.constant(8)
#: the most states :data:`packed_forward` handles
PACK_MAX_STATES = int(PACK_LANES) * int(LANE_STATES)


def lanes_for_states(n_state: int) -> int:
    """Threads per block for ``n_state`` states: the fewest whole warps with <= LANE_STATES states per lane.

    N <= 256 -> 32 lanes (one warp: the per-step reduction is warp shuffles only).
    Raises ``ValueError`` for N > 8192 (more than 1024 lanes would be needed).
    """
    per_warp = WARP_LANES * int(LANE_STATES)
    lanes = WARP_LANES * max(1, -(-n_state // per_warp))
    if lanes > MAX_LANES:
        raise ValueError(f"n_state: the lanes forward handles N <= {MAX_LANES * int(LANE_STATES)}, got {n_state}")
    return lanes


@wp.kernel
def swap_last_axes(
    src: wp.array3d(dtype=Any),  # (B, N, L)
    dst: wp.array3d(dtype=Any),  # (B, L, N) out
):
    """``dst[b, t, n] = src[b, n, t]`` (B and C, a few MB: the writes are the coalesced side)."""
    b, t, n = wp.tid()
    dst[b, t, n] = src[b, n, t]


@wp.kernel
def transpose_2d(
    src: wp.array2d(dtype=Any),  # (R, C)
    dst: wp.array2d(dtype=Any),  # (C, R) out
):
    """``dst[j, i] = src[i, j]`` (``A`` / ``dA``: (dim, N) <-> (N, dim))."""
    j, i = wp.tid()
    dst[j, i] = src[i, j]


# the tiled kernels get modules of their own: a module is compiled for one block size, and the
# packed kernel's tile shapes only exist at block_dim 32 (swap_last_axes launches at Warp's default)
@wp.kernel(module="unique", enable_backward=False)
def lanes_forward(
    u: wp.array3d(dtype=Any),  # (B, L, D)
    dt: wp.array3d(dtype=Any),  # (B, L, D) effective step
    A: wp.array2d(dtype=Any),  # (D, N)
    Bt: wp.array3d(dtype=Any),  # (B, L, N)  (note: time before state)
    Ct: wp.array3d(dtype=Any),  # (B, L, N)
    D: wp.array(dtype=Any),  # (D,) or empty
    has_D: int,
    z: wp.array3d(dtype=Any),  # (B, L, D) or empty
    has_z: int,
    y_pre: wp.array3d(dtype=Any),  # (B, L, D) out when has_z: output before the gate
    y: wp.array3d(dtype=Any),  # (B, L, D) out
    last_state: wp.array3d(dtype=Any),  # (B, D, N) out when want_last
    want_last: int,
    h_ckpt: wp.array4d(dtype=Any),  # (B, nW, N, D) out when want_ckpt: state before each window
    want_ckpt: int,
):
    """One block per (b, d); lane ``j`` owns states ``j + k * block_dim`` for ``k < LANE_STATES``.

    Every lane of the block must reach each ``tile_sum`` / element read (they synchronise the
    block), so the time loop has no lane-dependent exit; idle states are masked with ``n < N``.
    """
    b, d, lane = wp.tid()
    L = u.shape[1]
    N = A.shape[1]
    lanes = wp.block_dim()
    zero = u.dtype(0.0)
    h = wp.vector(dtype=u.dtype, length=LANE_STATES)
    a = wp.vector(dtype=u.dtype, length=LANE_STATES)
    for k in range(LANE_STATES):
        n = lane + k * lanes
        if n < N:
            a[k] = A[d, n]
    skip = zero
    if has_D != 0:
        skip = D[d]
    for t in range(L):
        if want_ckpt != 0 and t % WINDOW == 0:
            for k in range(LANE_STATES):
                n = lane + k * lanes
                if n < N:
                    h_ckpt[b, t // WINDOW, n, d] = h[k]
        dtv = dt[b, t, d]
        uv = u[b, t, d]
        du = dtv * uv
        acc = zero
        for k in range(LANE_STATES):
            n = lane + k * lanes
            if n < N:
                hk = wp.exp(dtv * a[k]) * h[k] + du * Bt[b, t, n]
                h[k] = hk
                acc += Ct[b, t, n] * hk
        total = wp.tile_sum(wp.tile(acc))[0] + skip * uv  # every lane takes part (block-wide sync)
        if lane == 0:
            if has_z != 0:
                y_pre[b, t, d] = total
                zv = z[b, t, d]
                total = total * zv * sigmoid(zv)
            y[b, t, d] = total
    if want_last != 0:
        for k in range(LANE_STATES):
            n = lane + k * lanes
            if n < N:
                last_state[b, d, n] = h[k]


@wp.kernel(module="unique", enable_backward=False)
def packed_forward(
    u: wp.array3d(dtype=Any),  # (B, L, D)
    dt: wp.array3d(dtype=Any),  # (B, L, D) effective step
    A: wp.array2d(dtype=Any),  # (D, N), N <= PACK_LANES * LANE_STATES
    Bt: wp.array3d(dtype=Any),  # (B, L, N)
    Ct: wp.array3d(dtype=Any),  # (B, L, N)
    ysum: wp.array3d(dtype=Any),  # (B, L, D) out: sum_n C h (no skip term, no gate)
    last_state: wp.array3d(dtype=Any),  # (B, D, N) out when want_last
    want_last: int,
    h_ckpt: wp.array4d(dtype=Any),  # (B, nW, N, D) out when want_ckpt: state before each window
    want_ckpt: int,
):
    """Small-N layout: one warp holds PACK_CHANNELS channels x PACK_LANES lanes (block_dim 32).

    Lane ``j`` of channel slot ``c`` owns states ``j + k * PACK_LANES``; the per-step sums over
    each channel's lanes are one segmented tile reduction (reshape to (channels, lanes), sum
    over axis 1) stored straight into ``ysum[b, t, d0:d0 + PACK_CHANNELS]`` (out-of-range
    channels of the last block are masked by the store's bounds check; their lanes compute a
    clamped duplicate channel and write nothing else).
    """
    b, blk, lane = wp.tid()
    L = u.shape[1]
    n_dim = u.shape[2]
    N = A.shape[1]
    c = lane // PACK_LANES
    j = lane - c * PACK_LANES
    d0 = blk * PACK_CHANNELS
    d = wp.min(d0 + c, n_dim - 1)
    zero = u.dtype(0.0)
    h = wp.vector(dtype=u.dtype, length=LANE_STATES)
    a = wp.vector(dtype=u.dtype, length=LANE_STATES)
    for k in range(LANE_STATES):
        n = j + k * PACK_LANES
        if n < N:
            a[k] = A[d, n]
    for t in range(L):
        if want_ckpt != 0 and t % WINDOW == 0 and d0 + c < n_dim:
            for k in range(LANE_STATES):
                n = j + k * PACK_LANES
                if n < N:
                    h_ckpt[b, t // WINDOW, n, d] = h[k]
        dtv = dt[b, t, d]
        du = dtv * u[b, t, d]
        acc = zero
        for k in range(LANE_STATES):
            n = j + k * PACK_LANES
            if n < N:
                hk = wp.exp(dtv * a[k]) * h[k] + du * Bt[b, t, n]
                h[k] = hk
                acc += Ct[b, t, n] * hk
        sums = wp.tile_sum(wp.tile_reshape(wp.tile(acc), shape=(PACK_CHANNELS, PACK_LANES)), axis=1)
        wp.tile_store(ysum[b, t], sums, offset=(d0,))
    if want_last != 0 and d0 + c < n_dim:
        for k in range(LANE_STATES):
            n = j + k * PACK_LANES
            if n < N:
                last_state[b, d, n] = h[k]


def _declare_overloads() -> None:
    """Both float overloads up front so the module compiles once per device and block size."""
    for scalar in (wp.float32, wp.float64):
        a1, a2, a3, a4 = wp.array(dtype=scalar), wp.array2d(dtype=scalar), wp.array3d(dtype=scalar), wp.array4d(dtype=scalar)
        wp.overload(swap_last_axes, {"src": a3, "dst": a3})
        wp.overload(transpose_2d, {"src": a2, "dst": a2})
        wp.overload(
            lanes_forward,
            {"u": a3, "dt": a3, "A": a2, "Bt": a3, "Ct": a3, "D": a1, "z": a3, "y_pre": a3, "y": a3, "last_state": a3,
             "h_ckpt": a4},
        )
        wp.overload(
            packed_forward, {"u": a3, "dt": a3, "A": a2, "Bt": a3, "Ct": a3, "ysum": a3, "last_state": a3, "h_ckpt": a4}
        )


_declare_overloads()
