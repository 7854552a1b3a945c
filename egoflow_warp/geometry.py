"""Rotation representations and rigid-pose helpers (pure torch, batched over any leading dims).

Conventions (see DESIGN.md):

* rotation matrices ``R`` are object-to-world, shape ``(..., 3, 3)``;
* the 6D representation ``r6`` is the first two **columns** of ``R`` stacked,
  ``r6 = [R[:, 0], R[:, 1]]``, shape ``(..., 6)`` (Zhou et al., CVPR 2019);
* quaternions are **wxyz** at every public boundary (HOT3D's order);
* a trajectory frame is ``x = [p(3), r6(6)]``, shape ``(..., 9)``, metres.

Every function here is differentiable with torch autograd and returns finite values for
degenerate input (zero vectors, parallel columns, antipodal quaternions).
"""

from __future__ import annotations

import torch

__all__ = [
    "rot6d_to_matrix",
    "matrix_to_rot6d",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "quaternion_slerp",
    "geodesic_distance",
    "axis_angle_to_matrix",
    "rotation_z",
    "pose9_from_pr",
    "pose9_to_pr",
    "IDENTITY_R6",
]

_EPS = 1e-8

#: The 6D representation of the identity rotation.
IDENTITY_R6 = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


def _safe_normalize(v: torch.Tensor, fallback: torch.Tensor) -> torch.Tensor:
    """Normalise ``v`` along the last dim; where ``|v|`` is ~0 return ``fallback`` (unit)."""
    norm = v.norm(dim=-1, keepdim=True)
    ok = norm > _EPS
    # where() on both the numerator and the denominator keeps the gradient finite at 0.
    safe_norm = torch.where(ok, norm, torch.ones_like(norm))
    return torch.where(ok, v / safe_norm, fallback.expand_as(v))


def _any_perpendicular(a: torch.Tensor) -> torch.Tensor:
    """A unit vector perpendicular to the unit vector ``a`` (..., 3): ``e_y`` made orthogonal to
    ``a`` (so the x axis maps to the identity frame), or ``e_z`` where ``a`` is near ``+-e_y``."""
    ey = torch.tensor([0.0, 1.0, 0.0], dtype=a.dtype, device=a.device).expand_as(a)
    ez = torch.tensor([0.0, 0.0, 1.0], dtype=a.dtype, device=a.device).expand_as(a)
    helper = torch.where(a[..., 1:2].abs() > 0.9, ez, ey)
    perp = helper - (a * helper).sum(-1, keepdim=True) * a
    return perp / perp.norm(dim=-1, keepdim=True).clamp_min(_EPS)


def rot6d_to_matrix(r6: torch.Tensor) -> torch.Tensor:
    """6D rotation ``(..., 6)`` -> rotation matrix ``(..., 3, 3)`` by Gram–Schmidt.

    ``b1 = a1/|a1|``, ``b2 = normalise(a2 - (b1.a2) b1)``, ``b3 = b1 x b2``; the columns of the
    result are ``[b1, b2, b3]``. Degenerate input never gives NaN: a zero ``a1`` maps to the
    x axis, and an ``a2`` (anti)parallel to ``a1`` is replaced by a fixed perpendicular vector.
    """
    if r6.shape[-1] != 6:
        raise ValueError(f"r6: expected shape (..., 6), got {tuple(r6.shape)}")
    a1, a2 = r6[..., 0:3], r6[..., 3:6]
    ex = torch.tensor([1.0, 0.0, 0.0], dtype=r6.dtype, device=r6.device)
    b1 = _safe_normalize(a1, ex)
    u2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = _safe_normalize(u2, _any_perpendicular(b1.detach()))
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix ``(..., 3, 3)`` -> 6D ``(..., 6)``: its first two columns, stacked."""
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R: expected shape (..., 3, 3), got {tuple(R.shape)}")
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Quaternion **wxyz** ``(..., 4)`` -> rotation matrix ``(..., 3, 3)``.

    The quaternion is normalised first; a zero quaternion maps to the identity.
    """
    if q.shape[-1] != 4:
        raise ValueError(f"q: expected shape (..., 4) in wxyz order, got {tuple(q.shape)}")
    ident = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=q.dtype, device=q.device)
    w, x, y, z = _safe_normalize(q, ident).unbind(-1)
    row0 = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1)
    row1 = torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1)
    row2 = torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)
    return torch.stack([row0, row1, row2], dim=-2)


def matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix ``(..., 3, 3)`` -> unit quaternion **wxyz** ``(..., 4)`` with ``w >= 0``.

    Uses the numerically stable branch per element (largest diagonal term), so it is accurate
    near 180 degrees as well.
    """
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R: expected shape (..., 3, 3), got {tuple(R.shape)}")
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    # Four candidate (unnormalised) quaternions, each well conditioned in its own region.
    cands = torch.stack(
        [
            torch.stack([1 + m00 + m11 + m22, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1),
            torch.stack([R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0]], -1),
            torch.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1]], -1),
            torch.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22], -1),
        ],
        dim=-2,
    )  # (..., 4, 4)
    pick = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1).argmax(-1)
    q = torch.gather(cands, -2, pick[..., None, None].expand(*pick.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_slerp(q0: torch.Tensor, q1: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Spherical interpolation between unit wxyz quaternions along the shorter arc.

    ``q0, q1: (..., 4)``, ``s: (...)`` in [0, 1] (broadcast). Falls back to normalised
    linear interpolation when the quaternions are nearly equal.
    """
    q0 = q0 / q0.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    q1 = q1 / q1.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    dot = (q0 * q1).sum(-1, keepdim=True)
    q1 = torch.where(dot < 0, -q1, q1)
    dot = dot.abs().clamp(max=1.0)
    s = torch.as_tensor(s, dtype=q0.dtype, device=q0.device)[..., None]
    theta = torch.acos(dot)
    sin_theta = torch.sin(theta)
    near = sin_theta < 1e-6
    safe_sin = torch.where(near, torch.ones_like(sin_theta), sin_theta)
    w0 = torch.where(near, 1 - s, torch.sin((1 - s) * theta) / safe_sin)
    w1 = torch.where(near, s, torch.sin(s * theta) / safe_sin)
    q = w0 * q0 + w1 * q1
    return q / q.norm(dim=-1, keepdim=True).clamp_min(_EPS)


def geodesic_distance(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Angle of ``R1^T R2`` in radians, ``(..., 3, 3) x (..., 3, 3) -> (...)``, in [0, pi].

    Computed as ``atan2(|vee(M - M^T)| / 2, (tr M - 1) / 2)`` rather than ``acos`` of the trace,
    so it is accurate (and its gradient finite) near 0 and near pi.
    """
    if R1.shape[-2:] != (3, 3) or R2.shape[-2:] != (3, 3):
        raise ValueError(f"R1, R2: expected (..., 3, 3), got {tuple(R1.shape)} and {tuple(R2.shape)}")
    M = R1.transpose(-1, -2) @ R2
    cos = (M[..., 0, 0] + M[..., 1, 1] + M[..., 2, 2] - 1) / 2
    axis = torch.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1)
    sq = (axis * axis).sum(-1)
    # sqrt with a safe gradient at 0: d/dx sqrt(x) is infinite at x = 0.
    sin = torch.where(sq > 1e-30, sq.clamp_min(1e-30).sqrt(), torch.zeros_like(sq)) / 2
    return torch.atan2(sin, cos)


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rotation vector ``(..., 3)`` (axis * angle, radians) -> rotation matrix ``(..., 3, 3)``."""
    if axis_angle.shape[-1] != 3:
        raise ValueError(f"axis_angle: expected shape (..., 3), got {tuple(axis_angle.shape)}")
    angle = axis_angle.norm(dim=-1, keepdim=True)
    half = angle / 2
    small = angle < 1e-8
    # sin(x/2)/x -> 1/2 as x -> 0
    k = torch.where(small, torch.full_like(angle, 0.5), torch.sin(half) / torch.where(small, torch.ones_like(angle), angle))
    q = torch.cat([torch.cos(half), axis_angle * k], dim=-1)
    return quaternion_to_matrix(q)


def rotation_z(yaw: torch.Tensor | float, *, dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
    """Rotation about +z by ``yaw`` radians: ``(...) -> (..., 3, 3)``."""
    yaw = torch.as_tensor(yaw, dtype=dtype, device=device)
    c, s = torch.cos(yaw), torch.sin(yaw)
    z, o = torch.zeros_like(yaw), torch.ones_like(yaw)
    return torch.stack([torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)], -2)


def pose9_from_pr(position: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Position ``(..., 3)`` and rotation ``(..., 3, 3)`` -> trajectory frame ``(..., 9)``."""
    return torch.cat([position, matrix_to_rot6d(R)], dim=-1)


def pose9_to_pr(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Trajectory frame ``(..., 9)`` -> (position ``(..., 3)``, rotation ``(..., 3, 3)``)."""
    if x.shape[-1] != 9:
        raise ValueError(f"x: expected shape (..., 9) = [p, r6], got {tuple(x.shape)}")
    return x[..., :3], rot6d_to_matrix(x[..., 3:])

