"""Gradient-guided sampling (EgoFlow, Sec. 3.3) and a sampler-agnostic guidance object.

The paper's guidance: at every ODE integration step, before the update ``x <- x - dt * v``, the
model's velocity is refined by ``K`` gradient-descent steps

    v <- v - lr * dJ(x_t - dt * v) / dv,      J = w_coll J_coll + w_rot J_rot + w_vel J_vel,

with ``J`` (see :func:`egoflow_warp.costs.total_cost`) evaluated on the **metric** trajectory: the
candidate next state ``x_t - dt * v`` de-normalised, with the observed history frames prepended.
History frames are inputs only: they are never changed. Paper defaults: ``K = 50``, ``lr = 0.1``,
``margin = 0.05 m``, ``w_rot = w_vel = 2``, trajectory ``dt = 0.05 s`` (20 fps).

Sign convention (EgoFlow's, used throughout this package): ``t = 1`` is noise, ``t = 0`` data, and
the sampler integrates ``x <- x - dt * v`` with ``v ≈ x1 - x0``. Libraries with the opposite
convention (``t = 0`` noise, ``x <- x + dt * u``) pass ``v = -u``, or use :class:`Guidance`'s
:meth:`Guidance.project` / :meth:`Guidance.grad`, which are convention-free.

Spaces: ``x_t``, ``v`` and ``history`` are in the sampler's space. With a ``normalizer`` (any
object with ``mean`` and ``std``, tensors ``(9,)``, such that ``denormalize(x) = x * std + mean``)
the cost is evaluated on ``x * std + mean`` and the gradient is chained back (``dJ/dx = std *
dJ/dX``); without one the sampler's space is metric.

Backends (``GuidanceConfig.backend``), all computing the same thing:

* ``"fused"``: one Warp kernel launch per ODE step runs all ``K`` steps (cost, hand-written
  gradient, update); on CUDA one thread block per trajectory, on CPU one thread walks a
  trajectory. Does not support ``object_points``.
* ``"tape"``: per inner step a ``wp.Tape`` records the trajectory composition and the cost kernel
  (:mod:`egoflow_warp.kernels.costs`), ``tape.backward`` gives ``dJ/dv``, an update kernel applies it;
  buffers are allocated once; the ``K``-step loop is captured once in a graph and replayed (a CUDA
  graph on the GPU, Warp's recorded launch list on the CPU: 9x less Python overhead at B=1), cached
  in a :class:`Guidance`.
* ``"torch"``: the reference, torch autograd over :mod:`egoflow_warp.reference.costs`.
* ``"auto"`` (default): ``"fused"``, or ``"tape"`` when ``object_points`` is given.

The fused backend has kernels computing the same thing (``GuidanceConfig.fused_variant``):
``"v1"`` (:func:`egoflow_warp.kernels.guidance.fused_guidance_kernel`), ``"v2"``
(:func:`egoflow_warp.kernels.guidance_v2.fused_guidance_v2_kernel`: each smoothness term evaluated
once per inner step, two barriers per step, per-frame box candidate lists), and ``"v1r"`` /
``"v2r"`` (those capped at 128 registers per thread on CUDA, so 8 blocks of 64 threads share an
SM; identical on CPU). ``"auto"`` (default) takes the fastest *measured* one
(:func:`egoflow_warp.guidance_backends.auto_fused_variant`): v2 on CPU (1.5-1.9x faster than v1
on the 2-core CPU, bitwise the same result); on an H100 v2 up to 256 trajectories (1.3x faster
than v1 at B=1) and v1r above (26.7 ms at B=1024, vs 31.6 ms for v1 and 47.0 ms for v2).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import torch

from .checks import check_nonnegative, check_positive, check_same_device, check_tensor
from .cost_inputs import check_boxes_for, check_object_points
from .scene import Boxes

__all__ = ["GuidanceConfig", "guide_velocity", "Guidance", "NormalizerLike", "lr_steps", "TARGETS", "BACKENDS", "LR_SCHEDULES",
           "FUSED_VARIANTS"]

TARGETS = ("next_state", "clean_sample")
BACKENDS = ("auto", "fused", "tape", "torch")
LR_SCHEDULES = ("constant", "linear", "cosine")
LR_SCHEDULE_OVER = ("inner", "ode")
FUSED_VARIANTS = ("auto", "v1", "v1r", "v2", "v2r")


class NormalizerLike(Protocol):
    """What guidance needs of a normaliser: ``denormalize(x) = x * std + mean`` per coordinate."""

    mean: torch.Tensor  # (9,)
    std: torch.Tensor  # (9,)


@dataclass(frozen=True)
class GuidanceConfig:
    """Options of gradient guidance; the defaults are the paper's.

    * ``steps`` (K, paper 50), ``lr`` (paper 0.1): inner gradient steps per ODE step and their size.
    * ``margin`` (m, paper 0.05), ``w_coll`` (1), ``w_rot`` (paper 2), ``w_vel`` (paper 2),
      ``traj_dt`` (s, paper 0.05 = 20 fps): the cost (:func:`egoflow_warp.costs.total_cost`).
    * ``collision`` / ``rotation`` / ``velocity``: switch a term off (same as weight 0).
    * ``vel_eps`` (m/s, paper 0): ``0`` uses the paper's ``||a||`` (``a_k = v_{k+1} - v_k``, m/s),
      whose gradient ``a/||a||`` has unit length however small ``a`` is, so fixed-size steps
      overshoot and chatter around ``a = 0``: each inner step moves a frame by up to
      ``lr * dt_ode^2 * w_vel / traj_dt * 4`` (4 cm at the paper's settings). Measured
      (``tests/test_guidance.py``): one ODE step of the paper's guidance moves a straight line
      by 1.6 cm. ``vel_eps > 0`` uses ``sqrt(||a||^2 + eps^2) - eps``: the same far from zero,
      quadratic near it. Fixed steps are stable once ``vel_eps > 8 w_vel lr dt_ode^2 / traj_dt^2``
      (1.6 m/s at the paper's settings): with ``vel_eps = 2`` the same line moves by 0.14 mm
      (its 0.1 mm input noise), while ``vel_eps = 1`` still chatters (1.6 cm).
    * ``junction``: also penalise the two accelerations straddling the last history frame
      (off in the paper).
    * ``target``: ``"next_state"`` (paper) evaluates ``J`` on ``x_t - dt_ode * v``;
      ``"clean_sample"`` on the predicted data ``x_t - t * v`` (needs ``t``), which judges the
      final trajectory rather than the next, still noisy, state: stronger guidance early on.
    * ``grad_clip`` (None = off, paper): clip the per-trajectory L2 norm of ``dJ/dv`` to this value
      before each step (bounds the step when a frame is deep inside a box or ``a`` tiny).
    * ``lr_schedule``: ``"constant"`` (paper), ``"linear"`` (``lr (1 - s)``), ``"cosine"``
      (``lr (1 + cos(pi s)) / 2``), where the progress ``s`` in ``[0, 1)`` runs
      ``lr_schedule_over="inner"``: over the K inner steps of each ODE step (``s = k/K``, decaying
      steps damp chatter), or ``"ode"``: over the sampling run (``s = 1 - t``, needs ``t``; strong
      guidance while noisy, gentle near the data).
    * ``backend``: ``"auto" | "fused" | "tape" | "torch"`` (module docstring).
    * ``fused_variant``: ``"auto" | "v1" | "v1r" | "v2" | "v2r"``, the kernel of the fused backend (module
      docstring); all give the same result up to float rounding (on CPU bitwise), they differ
      only in speed.

    Invalid values raise ``ValueError`` naming the field.
    """

    steps: int = 50
    lr: float = 0.1
    margin: float = 0.05
    w_coll: float = 1.0
    w_rot: float = 2.0
    w_vel: float = 2.0
    traj_dt: float = 0.05
    collision: bool = True
    rotation: bool = True
    velocity: bool = True
    vel_eps: float = 0.0
    junction: bool = False
    target: str = "next_state"
    grad_clip: float | None = None
    lr_schedule: str = "constant"
    lr_schedule_over: str = "inner"
    backend: str = "auto"
    fused_variant: str = "auto"

    def __post_init__(self) -> None:
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 0:
            raise ValueError(f"steps: expected an int >= 0, got {self.steps!r}")
        for name in ("lr", "margin", "w_coll", "w_rot", "w_vel", "vel_eps"):
            check_nonnegative(name, getattr(self, name))
        check_positive("traj_dt", self.traj_dt)
        for name in ("collision", "rotation", "velocity", "junction"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: expected a bool, got {getattr(self, name)!r}")
        if self.grad_clip is not None:
            check_positive("grad_clip", self.grad_clip)
        for name, allowed in (("target", TARGETS), ("lr_schedule", LR_SCHEDULES),
                              ("lr_schedule_over", LR_SCHEDULE_OVER), ("backend", BACKENDS),
                              ("fused_variant", FUSED_VARIANTS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}: expected one of {allowed}, got {getattr(self, name)!r}")

    @property
    def weights(self) -> tuple[float, float, float]:
        """Effective ``(w_coll, w_rot, w_vel)`` with switched-off terms at 0."""
        return (self.w_coll if self.collision else 0.0, self.w_rot if self.rotation else 0.0,
                self.w_vel if self.velocity else 0.0)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def lr_steps(config: GuidanceConfig, t: float | None = None) -> list[float]:
    """The ``K`` step sizes of one ODE step (``config.lr_schedule``; ``t`` for ``over="ode"``)."""
    K = config.steps
    def shape(s: float) -> float:
        if config.lr_schedule == "linear":
            return 1.0 - s
        if config.lr_schedule == "cosine":
            return 0.5 * (1.0 + math.cos(math.pi * s))
        return 1.0
    if config.lr_schedule_over == "ode" and config.lr_schedule != "constant":
        if t is None:
            raise ValueError("t: lr_schedule_over='ode' needs the ODE time t of the step")
        return [config.lr * shape(min(max(1.0 - float(t), 0.0), 1.0))] * K
    return [config.lr * shape(k / K) for k in range(K)]


# ---------------------------------------------------------------------------------------- inputs
def _as_float(name: str, value: object) -> float:
    if isinstance(value, torch.Tensor):
        if value.numel() != 1:
            raise ValueError(f"{name}: expected a scalar, got a tensor of shape {tuple(value.shape)}")
        value = float(value)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return float(value)


def _prepare_inputs(x_t, v, boxes, history, normalizer, object_points):
    """Validate and bring every input to ``x_t``'s dtype/device; returns
    ``(history (Bh, H, 9), mean (9,), std (9,), boxes, object_points)``."""
    check_tensor("x_t", x_t, ("B", "N", 9))
    check_tensor("v", v, tuple(x_t.shape))
    if v.dtype != x_t.dtype:
        raise ValueError(f"v: dtype {v.dtype} differs from x_t's {x_t.dtype}")
    if x_t.shape[1] < 1:
        raise ValueError(f"x_t: expected at least one predicted frame, got shape {tuple(x_t.shape)}")
    B = x_t.shape[0]
    if history is None:
        history = x_t.new_zeros(1, 0, 9)
    else:
        check_tensor("history", history, None)
        if history.dim() == 2:
            history = history.unsqueeze(0)
        if history.dim() != 3 or history.shape[-1] != 9 or history.shape[0] not in (1, B):
            raise ValueError(f"history: expected shape (H, 9) or ({B}, H, 9), got {tuple(history.shape)}")
        if history.dtype != x_t.dtype:
            raise ValueError(f"history: dtype {history.dtype} differs from x_t's {x_t.dtype}")
    check_boxes_for(boxes, x_t, "x_t")
    if normalizer is None:
        mean, std = x_t.new_zeros(9), x_t.new_ones(9)
    else:
        mean, std = getattr(normalizer, "mean", None), getattr(normalizer, "std", None)
        check_tensor("normalizer.mean", mean, (9,))
        check_tensor("normalizer.std", std, (9,))
        if bool((std <= 0).any()):
            raise ValueError("normalizer.std: expected every entry > 0")
        check_same_device(x_t=x_t, **{"normalizer.mean": mean, "normalizer.std": std})
        for name, t in (("normalizer.mean", mean), ("normalizer.std", std)):
            if t.dtype != x_t.dtype:
                raise ValueError(f"{name}: dtype {t.dtype} differs from x_t's {x_t.dtype}")
    object_points = check_object_points(object_points, x_t, "x_t")
    check_same_device(x_t=x_t, v=v, history=history)
    return history, mean, std, boxes, object_points


def _coefficient(config: GuidanceConfig, dt_ode: float, t: float | None) -> float:
    """``c`` in ``X = x_t - c * v``: ``dt_ode`` (paper) or ``t`` (clean-sample target)."""
    if config.target == "clean_sample":
        if t is None:
            raise ValueError("t: target='clean_sample' needs the ODE time t of the step")
        return check_nonnegative("t", _as_float("t", t))
    return dt_ode


def resolve_backend(config: GuidanceConfig, object_points: torch.Tensor | None) -> str:
    """The backend that runs: ``"auto"`` -> ``"fused"``, or ``"tape"`` with ``object_points``
    (the fused kernel checks the object's centre only). An explicit ``"fused"`` with
    ``object_points`` raises."""
    if config.backend == "auto":
        return "tape" if object_points is not None else "fused"
    if config.backend == "fused" and object_points is not None:
        raise ValueError("object_points: not supported by backend='fused' (use 'auto', 'tape' or 'torch')")
    return config.backend


# ---------------------------------------------------------------------------------------- API
def guide_velocity(
    x_t: torch.Tensor,
    v: torch.Tensor,
    dt_ode: float,
    boxes: Boxes,
    config: GuidanceConfig | None = None,
    *,
    history: torch.Tensor | None = None,
    normalizer: NormalizerLike | None = None,
    object_points: torch.Tensor | None = None,
    t: float | None = None,
    return_costs: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Refine a velocity with ``config.steps`` guidance steps (the paper's guidance; module doc).

    Args:
        x_t: ``(B, N, 9)`` current ODE state of the ``N`` predicted frames (sampler space).
        v: ``(B, N, 9)`` the model's velocity at ``x_t`` (EgoFlow convention: ``x <- x - dt v``).
        dt_ode: the ODE step size (> 0; 1/20 for the paper's 20 Euler steps).
        boxes: scene boxes, shared ``(M,)`` or per sample ``(B, M)``, metric, ``x_t``'s dtype/device.
        config: :class:`GuidanceConfig` (paper defaults when ``None``).
        history: ``(H, 9)`` or ``(B, H, 9)`` observed frames prepended before the cost (sampler
            space; never modified), or ``None`` (no history).
        normalizer: ``mean``/``std`` ``(9,)`` of the sampler's space (module doc), or ``None``.
        object_points: ``(P, 3)`` / ``(B, P, 3)`` object-frame points checked for collision instead
            of the centre (backends ``tape``/``torch``; ``auto`` switches to ``tape``).
        t: the ODE time of this step, needed by ``target="clean_sample"`` and
            ``lr_schedule_over="ode"``.
        return_costs: also return ``J`` per trajectory before each step and after the last,
            ``(B, K + 1)``.

    Returns:
        the refined velocity ``(B, N, 9)`` (a new tensor; the inputs are not modified), and the
        costs if ``return_costs``.

    For repeated calls (every ODE step of a sampler) use :class:`Guidance`, which keeps the
    converted boxes, the buffers and the captured graph of the tape path.
    """
    guidance = Guidance(boxes, config, history=history, normalizer=normalizer, object_points=object_points)
    return guidance.refine_velocity(x_t, v, dt_ode, t=t, return_costs=return_costs)


class Guidance:
    """Guidance for any sampler: holds the scene, the config and the backend's buffers.

    * :meth:`refine_velocity` — ODE / flow samplers (EgoFlow's guidance, :func:`guide_velocity`);
    * :meth:`project` — plain gradient descent on a trajectory (a trajectory optimiser, or a
      projection step after any sampler's update);
    * :meth:`grad` / :meth:`cost_and_grad` — ``dJ/dx`` for classifier-guidance-style diffusion
      samplers (``x0_hat <- x0_hat - scale * grad``).

    Trajectories ``x`` are ``(B, N, 9)`` predicted frames in the sampler space; the ``history`` and
    ``normalizer`` given here are prepended / applied in every call, exactly as in
    :func:`guide_velocity`. History frames are never modified.
    """

    def __init__(
        self,
        boxes: Boxes,
        config: GuidanceConfig | None = None,
        *,
        history: torch.Tensor | None = None,
        normalizer: NormalizerLike | None = None,
        object_points: torch.Tensor | None = None,
    ) -> None:
        if config is None:
            config = GuidanceConfig()
        if not isinstance(config, GuidanceConfig):
            raise ValueError(f"config: expected a GuidanceConfig, got {type(config).__name__}")
        self.config = config
        self.boxes = boxes
        self.history = history
        self.normalizer = normalizer
        self.object_points = object_points
        self.backend = resolve_backend(config, object_points)
        self._runners: dict[tuple, Any] = {}

    # ------------------------------------------------------------------ internals
    def _runner(self, x: torch.Tensor):
        from . import guidance_backends as gb

        key = (self.backend, tuple(x.shape), x.dtype, str(x.device))
        runner = self._runners.get(key)
        if runner is None:
            history, mean, std, boxes, pts = _prepare_inputs(x, x, self.boxes, self.history, self.normalizer, self.object_points)
            cls = {"fused": gb.FusedRunner, "tape": gb.TapeRunner, "torch": gb.TorchRunner}[self.backend]
            runner = cls(self.config, B=x.shape[0], N=x.shape[1], history=history, mean=mean, std=std, boxes=boxes,
                         object_points=pts)
            self._runners[key] = runner
        return runner

    def _run(self, x_t, v, coef, lrs, return_costs):
        _prepare_inputs(x_t, v, self.boxes, None, None, None)
        runner = self._runner(x_t)
        v_new, costs = runner.run(x_t, v, coef, lrs)
        return (v_new, costs) if return_costs else v_new

    # ------------------------------------------------------------------ sampler entry points
    def refine_velocity(self, x_t: torch.Tensor, v: torch.Tensor, dt: float, *, t: float | None = None,
                        return_costs: bool = False):
        """EgoFlow guidance of one ODE step: the velocity after ``config.steps`` steps (see
        :func:`guide_velocity`); ``dt`` is the ODE step size (> 0)."""
        dt = check_positive("dt", _as_float("dt", dt))
        coef = _coefficient(self.config, dt, t)
        return self._run(x_t, v, coef, lr_steps(self.config, t), return_costs)

    def project(self, x: torch.Tensor, steps: int | None = None, *, lr: float | None = None,
                return_costs: bool = False):
        """Plain gradient descent on the trajectory: ``x <- x - lr * dJ/dx``, ``steps`` times
        (default ``config.steps``; ``lr`` default ``config.lr``, constant). Returns the new ``x``
        (and the costs ``(B, steps + 1)`` if ``return_costs``). Implemented as guidance of a zero
        velocity with ``x_t = x`` and unit coefficient (``x - v``), so every backend serves it."""
        steps = self.config.steps if steps is None else steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
            raise ValueError(f"steps: expected an int >= 0, got {steps!r}")
        lr = self.config.lr if lr is None else check_nonnegative("lr", _as_float("lr", lr))
        out = self._run(x, torch.zeros_like(x), 1.0, [lr] * steps, return_costs)
        if return_costs:
            v, costs = out
            return x - v, costs
        return x - out

    def cost_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``J`` ``(B,)`` of the trajectory ``x`` ``(B, N, 9)`` (history prepended, de-normalised)
        and ``dJ/dx`` ``(B, N, 9)`` in the sampler space (the chain rule through the normaliser
        applied; the fixed history frames get none)."""
        _prepare_inputs(x, x, self.boxes, None, None, None)
        return self._runner(x).cost_and_grad(x)

    def grad(self, x: torch.Tensor) -> torch.Tensor:
        """``dJ/dx`` ``(B, N, 9)`` (sampler space) for classifier-guidance-style samplers."""
        return self.cost_and_grad(x)[1]

    def cost(self, x: torch.Tensor) -> torch.Tensor:
        """``J`` ``(B,)`` of the trajectory ``x`` ``(B, N, 9)``."""
        return self.cost_and_grad(x)[0]
