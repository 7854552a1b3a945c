"""The one module of ``egoflow_warp.kernels`` that imports torch: zero-copy tensor <-> wp.array.

Conventions: the Warp device follows the tensor's device; launches go on torch's current CUDA
stream (:func:`launch_stream`) so torch and Warp work stays ordered without synchronising.

Helpers first (initialisation, devices, dtypes, boxes), then the torch autograd Functions.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

import torch
import warp as wp

from . import compat
from .interop import BOX_CHANNELS, WarpTypes, pack_boxes, warp_types

__all__ = ["init_warp", "warp_device", "to_warp", "launch_stream", "warp_scalar_type", "warp_types_of", "box_arrays",
           "packed_boxes", "selective_scan"]


def init_warp() -> None:
    """``wp.init()`` once, quietly (:func:`egoflow_warp.kernels.compat.init_warp`; Warp must be
    initialised before ``wp.from_torch``)."""
    compat.init_warp()


def warp_device(t: torch.Tensor) -> str:
    """The Warp device string for a tensor's device (``"cpu"`` or ``"cuda:i"``)."""
    if t.device.type == "cpu":
        return "cpu"
    if t.device.type == "cuda":
        return f"cuda:{t.device.index if t.device.index is not None else torch.cuda.current_device()}"
    raise ValueError(f"unsupported device {t.device}: Warp runs on cpu and cuda")


def warp_scalar_type(dtype: torch.dtype):
    """``wp.float32`` / ``wp.float64`` for a torch float dtype."""
    if dtype == torch.float32:
        return wp.float32
    if dtype == torch.float64:
        return wp.float64
    raise ValueError(f"expected float32 or float64, got {dtype}")


def warp_types_of(dtype: torch.dtype) -> WarpTypes:
    """The Warp types (scalar, vec3, vec6, vec9, mat33) of a torch float dtype (:mod:`.interop`)."""
    return warp_types(warp_scalar_type(dtype))


def to_warp(t: torch.Tensor, dtype=None, *, requires_grad: bool = False) -> wp.array:
    """Zero-copy view of a contiguous tensor as a ``wp.array`` (``dtype`` e.g. ``wp.vec3d``).

    Non-contiguous tensors are copied once to contiguous memory first (explicitly, never a
    dtype change); the array keeps the tensor it views alive.
    """
    init_warp()
    if not t.is_contiguous():
        t = t.contiguous()
    return wp.from_torch(t.detach(), dtype=dtype, requires_grad=requires_grad)


@contextlib.contextmanager
def launch_stream(t: torch.Tensor) -> Iterator[None]:
    """Run Warp launches on the torch current stream of ``t``'s device (no-op on CPU)."""
    if t.device.type == "cuda":
        init_warp()
        with wp.ScopedStream(wp.stream_from_torch(t.device)):
            yield
    else:
        yield


def box_arrays(center: torch.Tensor, size: torch.Tensor, rotation: torch.Tensor,
               valid: torch.Tensor) -> tuple[wp.array, wp.array, wp.array, wp.array]:
    """Box tensors ``(M, ...)`` or ``(Bb, M, ...)`` (``center``/``size`` ``(..., 3)``, ``rotation``
    ``(..., 3, 3)``, ``valid`` bool) -> the four ``(Bb, M)`` arrays of the cost kernels
    ``(centers vec3, rotations mat33, sizes vec3, valid bool)`` (:mod:`.interop`); zero-copy views
    of contiguous tensors, a shared set ``(M, ...)`` becomes ``Bb = 1``."""
    if center.dim() == 2:
        center, size, rotation, valid = center[None], size[None], rotation[None], valid[None]
    types = warp_types_of(center.dtype)
    return to_warp(center, types.vec3), to_warp(rotation, types.mat33), to_warp(size, types.vec3), to_warp(valid)


def packed_boxes(center: torch.Tensor, size: torch.Tensor, rotation: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """The packed layout ``(Bb, M, 16)`` of the fused guidance kernels (:func:`.interop.pack_boxes`)
    of box tensors as in :func:`box_arrays`: a new tensor of ``center``'s dtype and device."""
    arrays = box_arrays(center, size, rotation, valid)
    out = center.new_empty((*arrays[0].shape, BOX_CHANNELS))
    with launch_stream(center):
        pack_boxes(*arrays, packed=to_warp(out))
    return out


# ---------------------------------------------------------------------------------------------
# Selective scan (Mamba): torch.autograd.Function around the Warp kernels of .scan


def _scan_check(name: str, x: object, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """A tensor of exactly ``shape``, ``dtype`` and ``device``, else ValueError naming ``name``."""
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.is_complex():
        raise ValueError(f"{name}: complex tensors are not supported (real A only), got {x.dtype}")
    if x.dtype != dtype:
        raise ValueError(f"{name}: expected dtype {dtype} (the dtype of u), got {x.dtype}")
    if x.device != device:
        raise ValueError(f"{name}: expected device {device} (the device of u), got {x.device}")
    if tuple(x.shape) != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {tuple(x.shape)}")
    return x


def _scan_validate(u, delta, A, B, C, D, z, delta_bias, check_finite: bool) -> None:
    if not isinstance(u, torch.Tensor):
        raise ValueError(f"u: expected a torch.Tensor, got {type(u).__name__}")
    if u.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"u: expected dtype float32 or float64, got {u.dtype}")
    if u.dim() != 3 or min(u.shape) < 1:
        raise ValueError(f"u: expected shape (batch, dim, L) with every size >= 1, got {tuple(u.shape)}")
    if u.device.type not in ("cpu", "cuda"):
        raise ValueError(f"u: unsupported device {u.device}: Warp runs on cpu and cuda")
    batch, dim, length = u.shape
    _scan_check("delta", delta, (batch, dim, length), u.dtype, u.device)
    if not isinstance(A, torch.Tensor) or A.dim() != 2 or A.shape[0] != dim or A.shape[1] < 1:
        got = tuple(A.shape) if isinstance(A, torch.Tensor) else type(A).__name__
        raise ValueError(f"A: expected shape (dim={dim}, N) with N >= 1, got {got}")
    n_state = A.shape[1]
    _scan_check("A", A, (dim, n_state), u.dtype, u.device)
    _scan_check("B", B, (batch, n_state, length), u.dtype, u.device)
    _scan_check("C", C, (batch, n_state, length), u.dtype, u.device)
    optional = {"D": (D, (dim,)), "z": (z, (batch, dim, length)), "delta_bias": (delta_bias, (dim,))}
    for name, (x, shape) in optional.items():
        if x is not None:
            _scan_check(name, x, shape, u.dtype, u.device)
    if check_finite:
        named = {"u": u, "delta": delta, "A": A, "B": B, "C": C, "D": D, "z": z, "delta_bias": delta_bias}
        named = {k: v for k, v in named.items() if v is not None}
        ok = torch.stack([torch.isfinite(v).all() for v in named.values()])
        if not bool(ok.all()):  # one host sync for all inputs
            bad = [k for k, flag in zip(named, ok.tolist()) if not flag]
            raise ValueError(f"{', '.join(bad)}: contains NaN or Inf")


def _opt_warp(t: torch.Tensor | None) -> wp.array | None:
    return None if t is None else to_warp(t)


def _sequence_view(t: torch.Tensor | None) -> torch.Tensor | None:
    """(batch, dim, L) -> the (batch, L, dim) view the kernels index, without a copy when either the channel
    or the time axis is contiguous in memory (a time-major tensor, or a plain (batch, dim, L) one: the tiled
    kernels stage either along its contiguous axis); any other layout is copied to time-major once."""
    if t is None:
        return None
    v = t.transpose(1, 2)
    if v.stride(2) == 1 or v.stride(1) == 1:
        return v
    return v.contiguous()


def _view_warp(t: torch.Tensor) -> wp.array:
    """``wp.array`` view of a (possibly strided) tensor, no copy."""
    return wp.from_torch(t.detach())


def _opt_view(t: torch.Tensor | None) -> wp.array | None:
    return None if t is None else _view_warp(t)


class _SelectiveScanFunction(torch.autograd.Function):
    """Forward and backward are Warp kernels; tensors cross zero-copy on torch's current stream.

    The kernels index ``(batch, L, dim)`` sequences; (batch, dim, L) inputs (and the incoming gradient)
    are passed as transposed views without a copy when their channel or time axis is contiguous (the
    tiled kernels read both kinds in whole sectors; other layouts are copied once), and outputs are
    returned as (batch, dim, L) views of time-major memory.
    """

    @staticmethod
    def forward(ctx, u, delta, A, B, C, D, z, delta_bias, delta_softplus, return_last_state, forward_impl, backward_impl):
        from .scan import check_tiled_fits, checkpoint_shape, choose_backward_impl, selective_scan_forward

        u, delta, z = _sequence_view(u), _sequence_view(delta), _sequence_view(z)  # (B, L, D) views
        A, B, C = A.contiguous(), B.contiguous(), C.contiguous()
        D, delta_bias = (None if t is None else t.contiguous() for t in (D, delta_bias))
        batch, length, dim = u.shape
        grad = any(ctx.needs_input_grad)
        y = u.new_empty(u.shape)  # time-major
        if grad and backward_impl == "tiled":  # fail here, not in the middle of the backward
            check_tiled_fits("backward_impl", warp_device(u), u.element_size())
        # resolved once: it decides what the forward keeps and how the backward reads its sequences
        backward_impl = backward_impl or choose_backward_impl(warp_device(u), u.element_size())
        # the sequential backward reads dt; the tiled one recomputes it from delta
        keep_dt = grad and backward_impl == "sequential"
        dt = u.new_empty(u.shape) if keep_dt else None
        y_pre = u.new_empty(u.shape) if z is not None and grad else None
        last = u.new_empty(batch, dim, A.shape[1]) if return_last_state else None
        # the state before every WINDOW steps (1/16 of all states), kept only when a backward will run
        h_ckpt = u.new_empty(checkpoint_shape(batch, length, A.shape[1], dim)) if grad else None
        with launch_stream(u):
            selective_scan_forward(
                _view_warp(u), _view_warp(delta), to_warp(A), to_warp(B), to_warp(C), to_warp(y),
                D=_opt_warp(D), z=_opt_view(z), delta_bias=_opt_warp(delta_bias), delta_softplus=delta_softplus,
                dt=_opt_warp(dt), y_pre=_opt_warp(y_pre), last_state=_opt_warp(last), h_ckpt=_opt_warp(h_ckpt),
                impl=forward_impl,
            )
        ctx.save_for_backward(u, delta, dt, A, B, C, D, z, y_pre, delta_bias, h_ckpt)
        ctx.delta_softplus = bool(delta_softplus)
        ctx.backward_impl = backward_impl
        y = y.transpose(1, 2)  # (B, D, L) view
        return (y, last) if return_last_state else y

    @staticmethod
    def backward(ctx, dy, dlast=None):
        from .scan import selective_scan_backward

        u, delta, dt, A, B, C, D, z, y_pre, delta_bias, h_ckpt = ctx.saved_tensors  # (B, L, D) views
        dy = _sequence_view(dy)  # (both tiled kernels read time- or channel-contiguous sequences in place)
        du, ddelta = u.new_empty(u.shape), u.new_empty(u.shape)  # time-major, like every output
        dA = torch.empty_like(A)
        dB, dC = torch.empty_like(B), torch.empty_like(C)
        dD = torch.empty_like(D) if D is not None else None
        dz = z.new_empty(z.shape) if z is not None else None
        dbias = torch.empty_like(delta_bias) if delta_bias is not None else None
        with launch_stream(u):
            selective_scan_backward(
                _view_warp(dy), _view_warp(u), _view_warp(delta), _opt_warp(dt), to_warp(A), to_warp(B), to_warp(C),
                to_warp(du), to_warp(ddelta), to_warp(dA), to_warp(dB), to_warp(dC),
                D=_opt_warp(D), dD=_opt_warp(dD), z=_opt_view(z), y_pre=_opt_warp(y_pre), dz=_opt_warp(dz),
                delta_bias=_opt_warp(delta_bias), ddelta_bias=_opt_warp(dbias), delta_softplus=ctx.delta_softplus,
                dlast_state=None if dlast is None else to_warp(dlast.contiguous()), impl=ctx.backward_impl,
                h_ckpt=_opt_warp(h_ckpt),
            )
        dz = None if dz is None else dz.transpose(1, 2)
        return du.transpose(1, 2), ddelta.transpose(1, 2), dA, dB, dC, dD, dz, dbias, None, None, None, None


def selective_scan(
    u: torch.Tensor,
    delta: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    D: torch.Tensor | None = None,
    z: torch.Tensor | None = None,
    delta_bias: torch.Tensor | None = None,
    delta_softplus: bool = False,
    return_last_state: bool = False,
    *,
    forward_impl: str | None = None,
    backward_impl: str | None = None,
    check_finite: bool = True,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Selective scan (Mamba's S6) as Warp kernels, differentiable through torch autograd.

    Semantics of mamba-ssm's ``selective_scan_fn`` for real ``A`` and input-dependent ``B, C``
    of shape ``(batch, N, L)``::

        dt[b,d,t]  = delta[b,d,t] (+ delta_bias[d]);  dt = softplus(dt) if delta_softplus
        h[b,d,n,t] = exp(dt[b,d,t] * A[d,n]) * h[b,d,n,t-1] + dt[b,d,t] * B[b,n,t] * u[b,d,t]
                     (zero-order-hold decay, Euler input; h[..., -1] = 0)
        y[b,d,t]   = sum_n C[b,n,t] * h[b,d,n,t]  (+ D[d] * u[b,d,t])
        y          = y * silu(z)   if z is given   (silu(z) = z * sigmoid(z))

    Args:
        u: ``(batch, dim, L)`` input sequence.
        delta: ``(batch, dim, L)`` step sizes before bias/softplus (the scan expects the
            effective ``dt >= 0``; Mamba parameterises ``A < 0`` so ``exp(dt A) <= 1``).
        A: ``(dim, N)`` real state matrix (diagonal per channel); complex A is not supported.
        B, C: ``(batch, N, L)`` input and output projections (shared over ``dim``).
        D: optional ``(dim,)`` skip connection.
        z: optional ``(batch, dim, L)`` gate.
        delta_bias: optional ``(dim,)`` added to ``delta`` before the softplus.
        delta_softplus: apply ``softplus`` (threshold 20, like torch) to ``delta + delta_bias``.
        return_last_state: also return the final state ``h[..., L-1]`` of shape ``(batch, dim, N)``.
            Unlike mamba-ssm, gradients flowing into ``last_state`` are propagated too.
        forward_impl: force a forward schedule (keyword-only): ``"sequential"`` (one thread per
            lane group over the whole sequence; the CPU default) or ``"tiled"`` (a block of 32
            channels x a few states per thread, shared-memory tiles per 8-step chunk; the CUDA
            default; on CPU it runs as slow emulated lanes, for testing).  Default:
            :func:`egoflow_warp.kernels.scan.choose_forward_impl`.
        backward_impl: force a backward schedule (keyword-only), the same two names (either
            backward follows either forward); see :data:`egoflow_warp.kernels.scan.BACKWARD_IMPLS`.
        check_finite: reject NaN/Inf inputs (one host sync); pass False inside tight loops.

    Returns:
        ``y`` of shape ``(batch, dim, L)`` (a view of time-major memory: ``y.transpose(1, 2)`` is
        contiguous), or ``(y, last_state)``.

    All tensors share ``u``'s dtype (float32 or float64) and device (CPU or CUDA); anything else
    raises ``ValueError`` naming the argument (nothing is converted).  Gradients flow to every
    tensor input (u, delta, A, B, C, D, z, delta_bias), computed by hand-written Warp adjoint
    kernels that recompute the states from checkpoints every 16 steps instead of storing them
    (the forward saves those checkpoints when a gradient is needed: ``batch * dim * N * L / 16``
    values).  On CUDA the float32 ``exp`` is the hardware ``exp2`` (fast-math: relative error
    ~1e-6, far inside float32 training noise); float64 is exact to rounding.
    Numerically stable for long sequences and very negative ``dt * A``: no step divides by a
    product of decays.
    """
    _scan_validate(u, delta, A, B, C, D, z, delta_bias, check_finite)
    from .scan import BACKWARD_IMPLS, FORWARD_IMPLS

    if forward_impl is not None and forward_impl not in FORWARD_IMPLS:
        raise ValueError(f"forward_impl: expected one of {FORWARD_IMPLS} or None, got {forward_impl!r}")
    if backward_impl is not None and backward_impl not in BACKWARD_IMPLS:
        raise ValueError(f"backward_impl: expected one of {BACKWARD_IMPLS} or None, got {backward_impl!r}")
    init_warp()
    return _SelectiveScanFunction.apply(
        u, delta, A, B, C, D, z, delta_bias, bool(delta_softplus), bool(return_last_state), forward_impl, backward_impl
    )


# ---------------------------------------------------------------------------------------------
# Point clouds: farthest-point sampling, ball query, kNN (Warp kernels of .pointcloud). Outputs
# are indices (no gradient); gather features with torch afterwards so gradients reach them.

__all__ += ["farthest_point_sample", "ball_query", "knn"]


def _cloud_check(points: object, mask: object, check_finite: bool) -> torch.Tensor:
    """``points (B, N, 3)`` float32 on cpu/cuda and ``mask (B, N)`` bool (or None) on its device;
    returns the mask (all ``True`` when None)."""
    if not isinstance(points, torch.Tensor):
        raise ValueError(f"points: expected a torch.Tensor, got {type(points).__name__}")
    if points.dtype != torch.float32:
        raise ValueError(f"points: expected dtype float32 (the point-cloud kernels are float32), got {points.dtype}")
    if points.dim() != 3 or points.shape[2] != 3:
        raise ValueError(f"points: expected shape (B, N, 3), got {tuple(points.shape)}")
    warp_device(points)  # ValueError for devices Warp cannot run on
    if mask is None:
        mask = torch.ones(points.shape[:2], dtype=torch.bool, device=points.device)
    if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool:
        got = mask.dtype if isinstance(mask, torch.Tensor) else type(mask).__name__
        raise ValueError(f"mask: expected a bool tensor, got {got}")
    if tuple(mask.shape) != tuple(points.shape[:2]):
        raise ValueError(f"mask: expected shape {tuple(points.shape[:2])}, got {tuple(mask.shape)}")
    if mask.device != points.device:
        raise ValueError(f"mask: expected device {points.device} (the device of points), got {mask.device}")
    if check_finite and not bool(torch.isfinite(points).all()):
        raise ValueError("points: contains NaN or Inf")
    return mask


def _queries_check(name: str, x: object, points: torch.Tensor, check_finite: bool) -> None:
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.dtype != torch.float32:
        raise ValueError(f"{name}: expected dtype float32, got {x.dtype}")
    if x.dim() != 3 or x.shape[0] != points.shape[0] or x.shape[2] != 3:
        raise ValueError(f"{name}: expected shape ({points.shape[0]}, S, 3), got {tuple(x.shape)}")
    if x.device != points.device:
        raise ValueError(f"{name}: expected device {points.device} (the device of points), got {x.device}")
    if check_finite and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name}: contains NaN or Inf")


def _count_check(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name}: expected an int >= 1, got {value!r}")
    return value


def farthest_point_sample(points: torch.Tensor, mask: torch.Tensor | None, n: int, *, check_finite: bool = True) -> torch.Tensor:
    """Farthest-point sampling: ``idx (B, n)`` int64 positions into ``points (B, N, 3)``.

    Deterministic: starts at the lowest-index valid point; each next pick maximises the squared
    distance to the picks so far (lowest index on ties). Padding (``mask = False``; ``mask=None``:
    all valid) is never picked. With fewer distinct valid points than ``n`` the picks then cycle
    (slot ``j`` repeats slot ``j mod m``, ``m`` = distinct picks); a sample without valid points gets
    ``-1`` everywhere. float32 on CPU or CUDA; ``check_finite`` rejects NaN/Inf (one host sync).
    See :mod:`egoflow_warp.kernels.pointcloud` (and ``egoflow_warp.reference.farthest_point_sample_ref``).
    """
    from .pointcloud import launch_farthest_point_sample

    mask = _cloud_check(points, mask, check_finite)
    n = _count_check("n", n)
    B, N, _ = points.shape
    if B * N == 0:
        return torch.full((B, n), -1, dtype=torch.int64, device=points.device)
    idx = torch.empty((B, n), dtype=torch.int64, device=points.device)
    dist = torch.empty((B, N), dtype=torch.float32, device=points.device)
    with launch_stream(points):
        launch_farthest_point_sample(to_warp(points, wp.vec3f), to_warp(mask), to_warp(idx), dist=to_warp(dist))
    return idx


def ball_query(points: torch.Tensor, mask: torch.Tensor | None, centers: torch.Tensor, radius: float, k: int, *,
               return_count: bool = False, check_finite: bool = True) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Ball query (pointnet2's convention): ``idx (B, S, k)`` int64 positions into ``points``.

    For each centre of ``centers (B, S, 3)`` the first ``k`` valid points (index order) within
    ``radius`` metres (``|p - c|^2 <= radius^2``), the remaining slots repeating the first hit. An
    empty ball gives the nearest valid point in every slot (so gathers stay well-defined; compare
    distances or ask ``return_count=True`` for ``count (B, S)`` int64 = hits, 0 for an empty ball);
    only a sample without valid points gets ``-1``.
    """
    from .pointcloud import launch_ball_query

    mask = _cloud_check(points, mask, check_finite)
    _queries_check("centers", centers, points, check_finite)
    k = _count_check("k", k)
    if isinstance(radius, bool) or not isinstance(radius, (int, float)) or not (0 <= radius < float("inf")):
        raise ValueError(f"radius: expected a finite number >= 0, got {radius!r}")
    B, S = centers.shape[:2]
    if B * S * points.shape[1] == 0:
        idx = torch.full((B, S, k), -1, dtype=torch.int64, device=points.device)
        return (idx, torch.zeros((B, S), dtype=torch.int64, device=points.device)) if return_count else idx
    idx = torch.empty((B, S, k), dtype=torch.int64, device=points.device)
    count = torch.empty((B, S), dtype=torch.int32, device=points.device)
    with launch_stream(points):
        launch_ball_query(to_warp(points, wp.vec3f), to_warp(mask), to_warp(centers, wp.vec3f), float(radius), to_warp(idx),
                          count=to_warp(count))
    return (idx, count.to(torch.int64)) if return_count else idx


def knn(points: torch.Tensor, mask: torch.Tensor | None, queries: torch.Tensor, k: int, *,
        check_finite: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """k nearest valid points: ``(idx (B, Q, k) int64, dist2 (B, Q, k) float32)`` for ``queries (B, Q, 3)``.

    Sorted by (squared distance in m^2, index). With fewer than ``k`` valid points the missing
    slots are ``-1`` with ``dist2 = +inf`` (inverse-distance weights ``1 / (dist2 + eps)`` are then 0).
    """
    from .pointcloud import launch_knn

    mask = _cloud_check(points, mask, check_finite)
    _queries_check("queries", queries, points, check_finite)
    k = _count_check("k", k)
    B, Q = queries.shape[:2]
    if B * Q * points.shape[1] == 0:
        return (torch.full((B, Q, k), -1, dtype=torch.int64, device=points.device),
                torch.full((B, Q, k), float("inf"), dtype=torch.float32, device=points.device))
    idx = torch.empty((B, Q, k), dtype=torch.int64, device=points.device)
    dist2 = torch.empty((B, Q, k), dtype=torch.float32, device=points.device)
    with launch_stream(points):
        launch_knn(to_warp(points, wp.vec3f), to_warp(mask), to_warp(queries, wp.vec3f), to_warp(idx), to_warp(dist2))
    return idx, dist2
