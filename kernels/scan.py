"""Raw-Warp entry points of the selective scan (wp.arrays in, wp.arrays out; no torch).

``selective_scan_forward`` / ``selective_scan_backward`` launch the kernels of one of two schedules
(:data:`FORWARD_IMPLS`, :data:`BACKWARD_IMPLS`) on the arrays' device and Warp's current stream:
``"sequential"`` (:mod:`.scan_forward`, :mod:`.scan_backward`: one thread per lane group over the
whole sequence, the CPU default) and ``"tiled"`` (:mod:`.scan_gpu`, :mod:`.scan_gpu_backward`:
32 channels x a few states per thread in a block, the CUDA default).  Semantics (mamba-ssm
``selective_scan_fn``)::

    dt = softplus(delta + delta_bias)         (bias / softplus only when given / asked)
    h[t] = exp(dt[t] * A) * h[t-1] + dt[t] * B[:, t] * u[t],   h[-1] = 0
    y[t] = C[:, t] . h[t] + D * u[t];   y *= silu(z)   (when z is given)

Shapes (note the **time-major** sequences, unlike the torch API): ``u, delta, z, y: (batch, L, dim)``,
``A: (dim, N)``, ``B, C: (batch, N, L)``, ``D, delta_bias: (dim,)``, ``last_state: (batch, dim, N)``;
float32 or float64.  ``A, B, C, D, delta_bias`` and every output are contiguous; the input
sequences ``u, delta, z, dy`` may also be strided views.  The ``tiled`` forward stages each one along
its contiguous axis (:func:`time_contiguous`), so a ``(batch, dim, L)`` tensor passed as its
transposed view is read in whole sectors without a copy; the ``tiled`` backward and the
``sequential`` schedule index any strides but are fastest on time-major memory (the torch bridge
copies its sequences time-major before a tiled backward).
Temporaries come from ``wp.empty`` on the current stream and are released on return.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Iterator

import warp as wp

from .scan_backward import backward_prepare, lane_backward, lane_backward_finish
from .scan_forward import STATE_GROUP, WINDOW, delta_prepare, scan_finish, scan_output
from .scan_gpu import CHANNELS, FORWARD_SHARED_ELEMENTS, MAX_WARPS, STATES, tiled_forward
from .scan_gpu_backward import (
    HISTORY_STEPS,
    HISTORY_STEPS_FOR_GROUPS,
    backward_shared_elements,
    sum_batch,
    sum_channel_tiles,
    tiled_backward,
)
from .tape_utils import accumulate_into, active_tape

__all__ = [
    "BACKWARD_IMPLS",
    "FORWARD_IMPLS",
    "MAX_GROUPS",
    "backward_history",
    "checkpoint_shape",
    "choose_backward_impl",
    "choose_forward_impl",
    "check_tiled_fits",
    "time_contiguous",
    "selective_scan_forward",
    "selective_scan_backward",
    "tiled_fits",
    "tiled_groups",
    "tiled_shared_bytes",
    "STATE_GROUP",
    "WINDOW",
]

#: forward schedules: "sequential" (CPU default) and "tiled" (CUDA default); see the module docstring
FORWARD_IMPLS = ("sequential", "tiled")
#: backward schedules, named like the forwards (either backward follows either forward)
BACKWARD_IMPLS = ("sequential", "tiled")
#: most warps (state groups of :data:`~.scan_gpu.STATES`) in one tiled block: 8 x 32 = 256 threads
#: (the kernels' shared buffers are sized for it), two blocks an SM at their 116-128 registers a thread
MAX_GROUPS = int(MAX_WARPS)


def _launch(kernel, **kwargs) -> None:
    """``wp.launch`` never recorded on a tape: these kernels' adjoints are the explicit backward
    (:func:`selective_scan_forward` records that one itself when a tape is active)."""
    wp.launch(kernel, record_tape=False, **kwargs)


def _launch_tiled(kernel, **kwargs) -> None:
    wp.launch_tiled(kernel, record_tape=False, **kwargs)


def time_contiguous(a: wp.array) -> int:
    """1 when consecutive steps of a ``(batch, L, dim)`` sequence are adjacent in memory (a ``(batch, dim, L)``
    tensor seen through a transposed view), else 0: the tiled kernels stage such an array along time."""
    if a.ndim != 3 or a.shape[1] < 2 or a.shape[2] < 2:
        return 0
    return int(a.strides[1] == wp.types.type_size_in_bytes(a.dtype))


def checkpoint_shape(batch: int, length: int, n_state: int, dim: int) -> tuple[int, int, int, int]:
    """Shape of ``h_ckpt``, the state before every ``WINDOW``-step window: ``(batch, ceil(L / WINDOW), N, dim)``."""
    return (batch, -(-length // WINDOW), n_state, dim)


def _check_arrays(u: wp.array, A: wp.array, **arrays: wp.array | None) -> None:
    """Clear errors for raw-Warp arrays of the wrong shape, dtype or device: the kernels index them without
    bounds checks.  ``u`` is ``(batch, L, dim)`` and ``A`` ``(dim, N)``; every other array (``None``: not given)
    is checked against the shape its name has in the scan's API."""
    if u.ndim != 3:
        raise ValueError(f"u: expected a (batch, L, dim) array, got shape {tuple(u.shape)}")
    batch, length, dim = u.shape
    if A.ndim != 2 or A.shape[0] != dim:
        raise ValueError(f"A: expected shape ({dim}, N) for u of shape {tuple(u.shape)}, got {tuple(A.shape)}")
    n_state = A.shape[1]
    sequence, states, channels = (batch, length, dim), (batch, n_state, length), (dim,)
    expected = {"delta": sequence, "dy": sequence, "du": sequence, "ddelta": sequence, "z": sequence, "dz": sequence,
                "y": sequence, "dt": sequence, "y_pre": sequence, "B": states, "C": states, "dB": states, "dC": states,
                "D": channels, "dD": channels, "delta_bias": channels, "ddelta_bias": channels, "dA": (dim, n_state),
                "last_state": (batch, dim, n_state), "dlast_state": (batch, dim, n_state)}
    for name, a in (("A", A), *arrays.items()):
        if a is None:
            continue
        if name != "A" and tuple(a.shape) != expected[name]:
            raise ValueError(f"{name}: expected shape {expected[name]} for u {tuple(u.shape)} and A {tuple(A.shape)}, "
                             f"got {tuple(a.shape)}")
        if a.dtype != u.dtype:
            raise ValueError(f"{name}: expected dtype {u.dtype.__name__} (u's), got {a.dtype.__name__}")
        if a.device != u.device:
            raise ValueError(f"{name}: expected device {u.device} (u's), got {a.device}")


def _check_checkpoints(h_ckpt: wp.array | None, u: wp.array, A: wp.array) -> None:
    if h_ckpt is not None:
        batch, length, dim = u.shape
        expected = checkpoint_shape(batch, length, A.shape[1], dim)
        if tuple(h_ckpt.shape) != expected:
            raise ValueError(f"h_ckpt: expected shape {expected}, got {tuple(h_ckpt.shape)}")


def choose_forward_impl(device) -> str:
    """The forward schedule used when none is forced: ``"sequential"`` on CPU, ``"tiled"`` on CUDA.

    On CPU (Warp runs a launch on one thread) the tiled kernels run as cooperative fibers, far
    slower; on CUDA the sequential schedule leaves the GPU latency-bound (see the README's scan
    benchmark for both, measured side by side).
    """
    return "sequential" if wp.get_device(device).is_cpu else "tiled"


def tiled_shared_bytes(itemsize: int, groups: int = MAX_GROUPS, history: int = HISTORY_STEPS[-1]) -> tuple[int, int]:
    """Shared memory per block (bytes) of the tiled forward and backward for ``itemsize``-byte floats (4: float32,
    8: float64), the backward's in blocks of ``groups`` warps keeping ``history`` steps of states (the defaults,
    the largest block with the shortest history, are what any tiled backward needs at least); the forward's is
    independent of the problem and the block size."""
    return FORWARD_SHARED_ELEMENTS * itemsize, backward_shared_elements(groups, history) * itemsize


def backward_history(max_shared_bytes: int, itemsize: int, groups: int) -> int | None:
    """The most steps of states (one of :data:`~.scan_gpu_backward.HISTORY_STEPS_FOR_GROUPS` ``[groups]``) that a
    tiled backward block of ``groups`` warps keeps within ``max_shared_bytes`` of shared memory, or ``None`` when
    none fits."""
    for history in HISTORY_STEPS_FOR_GROUPS[groups]:
        if tiled_shared_bytes(itemsize, groups, history)[1] <= max_shared_bytes:
            return history
    return None


def tiled_fits(max_shared_bytes: int, itemsize: int, groups: int = MAX_GROUPS) -> tuple[bool, bool]:
    """Whether the tiled forward / backward (blocks of ``groups`` warps) fit a device's opt-in shared memory per block."""
    return (FORWARD_SHARED_ELEMENTS * itemsize <= max_shared_bytes,
            backward_history(max_shared_bytes, itemsize, groups) is not None)


def choose_backward_impl(device, itemsize: int | None = None) -> str:
    """The backward schedule used when none is forced: ``"sequential"`` on CPU, ``"tiled"`` on CUDA.

    On a GPU the sequential schedule's atomics into ``dB``/``dC`` contend across all channels.  With
    ``itemsize`` (bytes per float) given, a GPU whose blocks cannot hold the tiled backward's shared
    memory (float64 needs at least 116 KB: more than an sm_75, sm_86 or sm_89 card allows) gets ``"sequential"``.
    """
    dev = wp.get_device(device)
    if dev.is_cpu:
        return "sequential"
    if itemsize is not None and not tiled_fits(dev.max_shared_memory_per_block, itemsize)[1]:
        return "sequential"
    return "tiled"


def check_tiled_fits(name: str, device, itemsize: int) -> None:
    """A clear error, instead of a failed launch, when a forced tiled backward cannot fit the device.

    (Only the backward can: the forward needs 17 / 35 KB, within every CUDA device's block.)"""
    dev = wp.get_device(device)
    if dev.is_cpu or tiled_fits(dev.max_shared_memory_per_block, itemsize)[1]:
        return
    raise ValueError(
        f"{name}='tiled': the tiled backward needs {tiled_shared_bytes(itemsize)[1]} bytes of shared memory "
        f"per block in {8 * itemsize}-bit floats, {dev.alias} allows {dev.max_shared_memory_per_block}; "
        f"use 'sequential' (or None: chosen per device) or float32")


def _tiled_history(history: int | None, device, itemsize: int, groups: int) -> int:
    """Steps of states a tiled backward thread keeps: ``history`` checked, or the most that fits the device."""
    dev = wp.get_device(device)
    limit = None if dev.is_cpu else dev.max_shared_memory_per_block
    if history is None:
        return HISTORY_STEPS[0] if limit is None else backward_history(limit, itemsize, groups)
    if history not in HISTORY_STEPS_FOR_GROUPS[groups]:
        raise ValueError(f"tiled_history={history}: blocks of {groups} warps (N <= {4 * groups}) keep one of "
                         f"{HISTORY_STEPS_FOR_GROUPS[groups]} steps")
    if limit is not None and tiled_shared_bytes(itemsize, groups, history)[1] > limit:
        raise ValueError(f"tiled_history={history}: the tiled backward's blocks of {groups} warps would need "
                         f"{tiled_shared_bytes(itemsize, groups, history)[1]} bytes of shared memory, {dev.alias} "
                         f"allows {limit}; use a shorter history or None")
    return history


def tiled_groups(n_state: int) -> int:
    """Warps per block of the tiled kernels: enough groups of ``STATES`` states for ``N``, as a power
    of two (each block size is one compiled module), at most :data:`MAX_GROUPS`; more states than
    one block holds are split over state blocks."""
    need = -(-n_state // int(STATES))
    groups = 1
    while groups < need and groups < MAX_GROUPS:
        groups *= 2
    return groups


@dataclass(frozen=True)
class _TiledPlan:
    """Launch geometry of the tiled kernels for one problem size."""

    groups: int
    state_blocks: int
    d_tiles: int

    @classmethod
    def of(cls, dim: int, n_state: int) -> "_TiledPlan":
        groups = tiled_groups(n_state)
        per_block = groups * int(STATES)
        state_blocks = -(-n_state // per_block)
        return cls(groups, state_blocks, -(-dim // int(CHANNELS)))

    def grid(self, batch: int) -> tuple[int, int, int]:
        return (batch, self.d_tiles, self.state_blocks)

    @property
    def block_dim(self) -> int:
        return 32 * self.groups


def _arrivals(plan: _TiledPlan, batch: int, device) -> wp.array:
    """The zeroed ``(batch, d_tiles)`` counters of the state blocks done, through which the last block of each
    ``(b, dtile)`` finishes the sums over the state blocks (empty when one block holds every state)."""
    if plan.state_blocks == 1:
        return wp.empty((0, 0), dtype=wp.int32, device=device)
    return wp.zeros((batch, plan.d_tiles), dtype=wp.int32, device=device)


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


def _empty_like_dims(ndim: int, dtype, device) -> wp.array:
    return wp.empty((0,) * ndim, dtype=dtype, device=device)


def _or_empty(a: wp.array | None, ndim: int, dtype, device) -> tuple[wp.array, int]:
    return (a, 1) if a is not None else (_empty_like_dims(ndim, dtype, device), 0)


def _gate_adjoint(dy: wp.array, z: wp.array | None, y_pre: wp.array | None, dz: wp.array | None, dtype, device) -> wp.array:
    """``g = dL/d y_pre`` (batch, L, dim) through the gate ``y = y_pre * silu(z)``, writing ``dz``; ``dy`` itself without ``z``."""
    if z is None:
        return dy
    g = wp.empty(dy.shape, dtype=dtype, device=device)
    _launch(backward_prepare, dim=dy.shape, inputs=[dy, z, y_pre, 1, g, dz], device=device)
    return g


def _check_impl(name: str, impl: str | None, choices: tuple[str, ...]) -> None:
    if impl is not None and impl not in choices:
        raise ValueError(f"{name}: expected one of {choices} or None, got {impl!r}")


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
    impl: str | None = None,
    backward_impl: str | None = None,
    tape: wp.Tape | None = None,
) -> None:
    """Forward scan into ``y`` (B, L, D).

    Optional outputs: ``dt`` (B, L, D) the effective step (the sequential backward reads it; the
    tiled one recomputes it), ``y_pre`` (B, L, D) the output before the ``silu(z)`` gate (needed by
    the backward when ``z`` is given), ``last_state`` (B, D, N) the final ``h``, ``h_ckpt``
    (B, ceil(L / WINDOW), N, D) the state before every ``WINDOW``-step window (the backward starts
    its replays there; 1/16 of all the states).  ``impl`` forces a schedule of
    :data:`FORWARD_IMPLS` (default :func:`choose_forward_impl`); both give the same outputs up to
    float rounding.

    Tape: when a ``wp.Tape`` is active (``with wp.Tape() as tape:`` or ``tape=``) and an input
    has ``requires_grad``, the call records :func:`selective_scan_backward` (schedule
    ``backward_impl``) on it: ``tape.backward(...)`` then reads ``y.grad`` (and
    ``last_state.grad`` when ``last_state`` requires grad) and *adds* dL/d input into the
    ``.grad`` of every input array that requires grad.  ``y`` (or ``last_state``) must then be
    allocated with ``requires_grad=True``; ``y_pre``/``h_ckpt`` are allocated here when not given
    and kept alive by the tape.
    """
    device, dtype = u.device, u.dtype
    _check_arrays(u, A, delta=delta, B=B, C=C, y=y, D=D, z=z, delta_bias=delta_bias, dt=dt, y_pre=y_pre,
                  last_state=last_state)
    batch, length, dim = u.shape
    _check_impl("impl", impl, FORWARD_IMPLS)
    inputs = {name: a for name, a in (("u", u), ("delta", delta), ("A", A), ("B", B), ("C", C), ("D", D), ("z", z),
                                      ("delta_bias", delta_bias)) if a is not None}
    taped = {name: a for name, a in inputs.items() if a.requires_grad}
    tape = active_tape(tape) if taped else None
    if tape is not None:
        if not (y.requires_grad or (last_state is not None and last_state.requires_grad)):
            raise ValueError("y: allocate it (or last_state) with requires_grad=True to record selective_scan_forward on a tape")
        _check_impl("backward_impl", backward_impl, BACKWARD_IMPLS)
        if z is not None and y_pre is None:
            y_pre = wp.empty((batch, length, dim), dtype=dtype, device=device)
        if h_ckpt is None:
            h_ckpt = wp.empty(checkpoint_shape(batch, length, A.shape[1], dim), dtype=dtype, device=device)
    _forward(u, delta, A, B, C, y, D=D, z=z, delta_bias=delta_bias, delta_softplus=delta_softplus, dt=dt,
             y_pre=y_pre, last_state=last_state, h_ckpt=h_ckpt, impl=impl)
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


def _forward(u, delta, A, B, C, y, *, D, z, delta_bias, delta_softplus, dt, y_pre, last_state, h_ckpt, impl) -> None:
    """The launches of :func:`selective_scan_forward` (arguments as there; nothing taped)."""
    device, dtype = u.device, u.dtype
    batch, length, dim = u.shape
    n_state = A.shape[1]
    _check_checkpoints(h_ckpt, u, A)
    impl = choose_forward_impl(device) if impl is None else impl
    _check_impl("impl", impl, FORWARD_IMPLS)
    ckpt, want_ckpt = _or_empty(h_ckpt, 4, dtype, device)
    last, want_last = _or_empty(last_state, 3, dtype, device)
    bias, has_bias = _or_empty(delta_bias, 1, dtype, device)
    d_arr, has_D = _or_empty(D, 1, dtype, device)
    z_arr, has_z = _or_empty(z, 3, dtype, device)
    want_pre = int(has_z and y_pre is not None)  # the output before the gate, kept for a backward
    pre = y_pre if want_pre else _empty_like_dims(3, dtype, device)
    if dt is not None or impl == "sequential":
        if dt is None:
            dt = wp.empty((batch, length, dim), dtype=dtype, device=device)
        _launch(delta_prepare, dim=(batch, length, dim), inputs=[delta, bias, has_bias, int(bool(delta_softplus)), dt],
                device=device)
    if impl == "sequential":
        n_groups = -(-n_state // STATE_GROUP)
        y_part = wp.empty((n_groups, batch, length, dim), dtype=dtype, device=device)
        _launch(scan_output, dim=(batch, n_groups, dim), inputs=[u, dt, A, B, C, y_part, last, want_last, ckpt, want_ckpt],
                device=device)
        _launch(scan_finish, dim=(batch, length, dim), inputs=[y_part, u, d_arr, has_D, z_arr, has_z, pre, want_pre, y],
                device=device)
        return
    plan = _TiledPlan.of(dim, n_state)
    direct = int(plan.state_blocks == 1)
    y_part = (_empty_like_dims(4, dtype, device) if direct
              else wp.empty((plan.state_blocks, batch, length, dim), dtype=dtype, device=device))
    with _cpu_blocks(device):
        _launch_tiled(
            tiled_forward, dim=plan.grid(batch), block_dim=plan.block_dim,
            inputs=[u, delta, A, B, C, d_arr, z_arr, has_z, bias, int(bool(delta_softplus)), time_contiguous(u),
                    time_contiguous(delta), time_contiguous(z_arr), direct, y, pre, want_pre, y_part, last, want_last,
                    ckpt, want_ckpt],
            device=device,
        )
    if not direct:
        _launch(scan_finish, dim=(batch, length, dim), inputs=[y_part, u, d_arr, has_D, z_arr, has_z, pre, want_pre, y],
                device=device)


def selective_scan_backward(
    dy: wp.array,
    u: wp.array,
    delta: wp.array,
    dt: wp.array | None,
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
    impl: str | None = None,
    h_ckpt: wp.array | None = None,
    tiled_history: int | None = None,
) -> None:
    """Gradients of a loss through :func:`selective_scan_forward`, written into the ``d*`` arrays.

    ``impl`` picks a schedule of :data:`BACKWARD_IMPLS` (default :func:`choose_backward_impl`:
    ``"sequential"`` on CPU, ``"tiled"`` on CUDA); both give the same gradients up to float
    rounding (the sequential one's atomic adds, and both schedules' ``dA``/``dD``/``ddelta_bias``
    atomics, are unordered).

    ``dy`` (B, L, D) is dL/dy (time-major like every sequence here); ``dlast_state`` (B, D, N), if
    given, dL/d last_state.  ``dt`` (may be ``None``: recomputed), ``y_pre`` and ``h_ckpt`` are the
    forward's saved outputs (``y_pre`` needed when ``z`` is given; ``h_ckpt``
    (B, ceil(L / WINDOW), N, D), the state before every window); when ``h_ckpt`` (or a needed
    ``y_pre``) is missing the forward is run again here to produce it.  ``dA``, ``dD`` and
    ``ddelta_bias`` are overwritten.  ``dD`` / ``dz`` / ``ddelta_bias`` are required exactly when
    ``D`` / ``z`` / ``delta_bias`` are given.
    """
    _check_arrays(u, A, dy=dy, delta=delta, dt=dt, B=B, C=C, du=du, ddelta=ddelta, dA=dA, dB=dB, dC=dC, D=D, dD=dD,
                  z=z, y_pre=y_pre, dz=dz, delta_bias=delta_bias, ddelta_bias=ddelta_bias, dlast_state=dlast_state)
    device, dtype = u.device, u.dtype
    batch, length, dim = u.shape
    n_state = A.shape[1]
    itemsize = wp.types.type_size_in_bytes(dtype)
    impl = choose_backward_impl(device, itemsize) if impl is None else impl
    _check_impl("impl", impl, BACKWARD_IMPLS)
    if impl == "tiled":
        check_tiled_fits("impl", device, itemsize)
    if tiled_history is not None and tiled_history not in HISTORY_STEPS:
        raise ValueError(f"tiled_history must be one of {HISTORY_STEPS} or None, got {tiled_history!r}")
    _check_checkpoints(h_ckpt, u, A)
    has_z = int(z is not None)
    if h_ckpt is None or (has_z and y_pre is None):  # replay the forward for what was not saved
        h_ckpt = wp.empty(checkpoint_shape(batch, length, n_state, dim), dtype=dtype, device=device)
        y_pre = wp.empty((batch, length, dim), dtype=dtype, device=device) if has_z else None
        _forward(u, delta, A, B, C, wp.empty((batch, length, dim), dtype=dtype, device=device), D=D, z=z,
                 delta_bias=delta_bias, delta_softplus=delta_softplus, dt=None, y_pre=y_pre, last_state=None,
                 h_ckpt=h_ckpt, impl=impl)
    q_end, has_q_end = _or_empty(dlast_state, 3, dtype, device)
    d_arr, has_D = _or_empty(D, 1, dtype, device)
    e1 = _empty_like_dims(1, dtype, device)
    dD_arr = dD if has_D else e1
    bias, has_bias = _or_empty(delta_bias, 1, dtype, device)
    dbias_arr = ddelta_bias if has_bias else e1
    for a in (dA, dD if has_D else None, ddelta_bias if has_bias else None):
        if a is not None:
            a.zero_()
    use_softplus = int(bool(delta_softplus))

    if impl == "sequential":
        if dt is None:
            dt = wp.empty((batch, length, dim), dtype=dtype, device=device)
            _launch(delta_prepare, dim=(batch, length, dim), inputs=[delta, bias, has_bias, use_softplus, dt], device=device)
        g = _gate_adjoint(dy, z, y_pre, dz, dtype, device)
        for a in (du, ddelta, dB, dC):
            a.zero_()
        _launch(lane_backward, dim=(batch, -(-n_state // STATE_GROUP), dim),
                inputs=[u, dt, A, B, C, g, h_ckpt, q_end, has_q_end, du, ddelta, dA, dB, dC], device=device)
        # the skip term, the softplus and the bias
        _launch(lane_backward_finish, dim=(batch, dim),
                inputs=[u, delta, g, d_arr, has_D, bias, has_bias, use_softplus, du, ddelta, dD_arr, dbias_arr],
                device=device)
        return
    plan = _TiledPlan.of(dim, n_state)
    history = _tiled_history(tiled_history, device, itemsize, plan.groups)
    direct = int(plan.state_blocks == 1)
    z_arr = z if has_z else _empty_like_dims(3, dtype, device)
    pre = y_pre if has_z else _empty_like_dims(3, dtype, device)
    dz_arr = dz if has_z else _empty_like_dims(3, dtype, device)
    s_part = (_empty_like_dims(4, dtype, device) if direct
              else wp.empty((2 * plan.state_blocks, batch, length, dim), dtype=dtype, device=device))
    arrivals = _arrivals(plan, batch, device)
    # the kernel's finish of several state blocks is compiled into 8-warp blocks only (tiled_backward's SPLIT): more
    # states than one block holds always fill 8 warps
    assert direct or plan.groups == MAX_GROUPS, plan
    dA_part = wp.empty((batch, n_state, dim), dtype=dtype, device=device)
    dB_part = wp.empty((plan.d_tiles, batch, n_state, length), dtype=dtype, device=device)
    dC_part = wp.empty((plan.d_tiles, batch, n_state, length), dtype=dtype, device=device)
    with _cpu_blocks(device):
        _launch_tiled(
            tiled_backward(plan.groups, history), dim=plan.grid(batch), block_dim=plan.block_dim,
            inputs=[u, delta, A, B, C, d_arr, z_arr, has_z, pre, bias, use_softplus, dy, time_contiguous(u), h_ckpt, q_end,
                    has_q_end, direct, du, ddelta, dz_arr, dD_arr, dbias_arr, s_part, arrivals, dA_part, dB_part,
                    dC_part],
            device=device,
        )
    _launch(sum_channel_tiles, dim=(batch, n_state, length), inputs=[dB_part, dB], device=device)
    _launch(sum_channel_tiles, dim=(batch, n_state, length), inputs=[dC_part, dC], device=device)
    _launch(sum_batch, dim=(n_state, dim), inputs=[dA_part, dA], device=device)
