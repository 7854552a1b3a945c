"""Oriented boxes: the scene representation every cost and evaluator works on.

A set of ``M`` boxes (fixtures or objects), optionally batched over leading dims ``(...)``:

* ``center``   ``(..., M, 3)``  metres, world frame;
* ``size``     ``(..., M, 3)``  **full** side lengths (not half extents), metres;
* ``rotation`` ``(..., M, 3, 3)`` box-to-world;
* ``valid``    ``(..., M)`` bool: padding slots are ``False`` and never affect any result.

The packed storage form is 12-D per box: ``[center(3), size(3), r6(6)]`` with ``r6`` the first
two columns of ``rotation``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import torch

from .checks import check_finite, check_same_device, check_tensor
from .geometry import matrix_to_rot6d, rot6d_to_matrix

__all__ = ["Boxes"]

_ORTHO_TOL = 1e-3


@dataclass(frozen=True, eq=False)
class Boxes:
    """A (batched, padded) set of oriented boxes. See the module docstring for shapes.

    Construction validates by default: finite values, ``size > 0`` where valid, rotations
    orthonormal with determinant +1 (within ``1e-3``), consistent shapes, one device, one dtype.
    Use :meth:`from_packed` for the 12-D form and :meth:`stack` to pad per-sample box sets of
    different counts into one batch.
    """

    center: torch.Tensor
    size: torch.Tensor
    rotation: torch.Tensor
    valid: torch.Tensor

    def __init__(
        self,
        center: torch.Tensor,
        size: torch.Tensor,
        rotation: torch.Tensor | None = None,
        valid: torch.Tensor | None = None,
        *,
        validate: bool = True,
    ) -> None:
        check_tensor("center", center, ("...", "M", 3), finite=False)
        if rotation is None:
            eye = torch.eye(3, dtype=center.dtype, device=center.device)
            rotation = eye.expand(*center.shape[:-1], 3, 3).contiguous()
        if valid is None:
            valid = torch.ones(center.shape[:-1], dtype=torch.bool, device=center.device)
        if validate:
            check_tensor("size", size, ("...", "M", 3), finite=False)
            check_tensor("rotation", rotation, ("...", "M", 3, 3), finite=False)
            check_tensor("valid", valid, None, dtypes=(torch.bool,))
            check_same_device(center=center, size=size, rotation=rotation, valid=valid)
            for name, t in (("center", center), ("size", size), ("rotation", rotation)):
                check_finite(name, t)
            lead = tuple(center.shape[:-1])
            for name, t, tail in (("size", size, (3,)), ("rotation", rotation, (3, 3)), ("valid", valid, ())):
                if tuple(t.shape) != lead + tail:
                    raise ValueError(f"{name}: expected shape {lead + tail} to match center {tuple(center.shape)}, got {tuple(t.shape)}")
            for name, t in (("size", size), ("rotation", rotation)):
                if t.dtype != center.dtype:
                    raise ValueError(f"{name}: dtype {t.dtype} differs from center's {center.dtype}")
            if bool((size[valid] <= 0).any()):
                raise ValueError("size: expected full side lengths > 0 for every valid box")
            if valid.any():
                Rv = rotation[valid].double()
                ortho_err = (Rv.transpose(-1, -2) @ Rv - torch.eye(3, dtype=Rv.dtype, device=Rv.device)).abs().amax()
                if float(ortho_err) > _ORTHO_TOL or bool((torch.linalg.det(Rv) < 0).any()):
                    raise ValueError(
                        f"rotation: expected orthonormal box-to-world matrices with det +1 "
                        f"(tolerance {_ORTHO_TOL}), max |R^T R - I| = {float(ortho_err):.3g}"
                    )
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "rotation", rotation)
        object.__setattr__(self, "valid", valid)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_packed(cls, packed: torch.Tensor, valid: torch.Tensor | None = None) -> "Boxes":
        """From the 12-D form ``(..., M, 12) = [center, size, r6]``; ``r6`` is Gram–Schmidt-ed."""
        check_tensor("packed", packed, ("...", "M", 12))
        return cls(packed[..., 0:3], packed[..., 3:6], rot6d_to_matrix(packed[..., 6:12]), valid)

    @classmethod
    def empty(cls, batch_shape: Sequence[int] = (), *, dtype: torch.dtype = torch.float32, device=None) -> "Boxes":
        """A set of zero boxes (collision costs on it are zero)."""
        z = torch.zeros(*batch_shape, 0, 3, dtype=dtype, device=device)
        return cls(z, z.clone(), torch.zeros(*batch_shape, 0, 3, 3, dtype=dtype, device=device))

    @classmethod
    def stack(cls, sets: Iterable["Boxes"], *, num_boxes: int | None = None) -> "Boxes":
        """Pad unbatched box sets ``(M_i,)`` of different counts to one batch ``(B, M)``.

        ``M = num_boxes`` or the largest ``M_i``; padding slots are invalid unit boxes at the
        origin (finite, so kernels never see garbage). Sets larger than ``num_boxes`` raise.
        """
        sets = list(sets)
        if not sets:
            raise ValueError("sets: expected at least one Boxes")
        for i, b in enumerate(sets):
            if b.center.dim() != 2:
                raise ValueError(f"sets[{i}]: expected an unbatched Boxes (M, 3), got center {tuple(b.center.shape)}")
        M = max(b.num_boxes for b in sets) if num_boxes is None else num_boxes
        ref = sets[0].center
        out = cls.padding((len(sets), M), dtype=ref.dtype, device=ref.device)
        for i, b in enumerate(sets):
            if b.num_boxes > M:
                raise ValueError(f"sets[{i}]: has {b.num_boxes} boxes, more than num_boxes={M}")
            m = b.num_boxes
            out.center[i, :m] = b.center
            out.size[i, :m] = b.size
            out.rotation[i, :m] = b.rotation
            out.valid[i, :m] = b.valid
        return out

    @classmethod
    def padding(cls, shape: Sequence[int], *, dtype: torch.dtype = torch.float32, device=None) -> "Boxes":
        """All-invalid boxes of batch+box shape ``shape`` (unit cubes at the origin)."""
        shape = tuple(shape)
        center = torch.zeros(*shape, 3, dtype=dtype, device=device)
        size = torch.ones(*shape, 3, dtype=dtype, device=device)
        rot = torch.eye(3, dtype=dtype, device=device).expand(*shape, 3, 3).contiguous()
        return cls(center, size, rot, torch.zeros(shape, dtype=torch.bool, device=device), validate=False)

    # ------------------------------------------------------------------ views
    @property
    def num_boxes(self) -> int:
        """``M``, padding slots included."""
        return self.center.shape[-2]

    @property
    def batch_shape(self) -> torch.Size:
        return self.center.shape[:-2]

    @property
    def device(self) -> torch.device:
        return self.center.device

    @property
    def dtype(self) -> torch.dtype:
        return self.center.dtype

    @property
    def half_extents(self) -> torch.Tensor:
        """``size / 2``, ``(..., M, 3)``."""
        return self.size / 2

    def packed(self) -> torch.Tensor:
        """The 12-D storage form ``(..., M, 12)``."""
        return torch.cat([self.center, self.size, matrix_to_rot6d(self.rotation)], dim=-1)

    def corners(self) -> torch.Tensor:
        """World-frame corners ``(..., M, 8, 3)``; corner ``k`` has signs from the bits of ``k``."""
        signs = torch.tensor(
            [[(k >> 0) & 1, (k >> 1) & 1, (k >> 2) & 1] for k in range(8)], dtype=self.dtype, device=self.device
        ) * 2 - 1  # (8, 3)
        local = signs * self.half_extents[..., None, :]  # (..., M, 8, 3)
        return self.center[..., None, :] + local @ self.rotation.transpose(-1, -2)

    def signed_distance(self, points: torch.Tensor) -> torch.Tensor:
        """Signed distance (metres, negative inside) from ``points (..., P, 3)`` (world) to every box:
        ``(..., P, M)``, the batch dims of ``points`` and the boxes broadcast. Padding slots are not
        masked (combine with ``valid``). Inigo Quilez's formula in each box frame, plain torch
        autograd (the oracle of the Warp kernels, see :mod:`egoflow_warp.reference.costs`).
        """
        rel = points[..., :, None, :] - self.center[..., None, :, :]  # (..., P, M, 3) world
        q = (rel[..., None, :] @ self.rotation[..., None, :, :, :]).squeeze(-2)  # R^T (p - c): box frame
        w = q.abs() - self.half_extents[..., None, :, :]
        return torch.linalg.vector_norm(w.clamp_min(0), dim=-1) + w.amax(dim=-1).clamp_max(0)

    def to(self, device=None, dtype: torch.dtype | None = None) -> "Boxes":
        """Move/cast (``valid`` stays bool)."""
        kw = {"device": device}
        fkw = dict(kw, dtype=dtype) if dtype is not None else kw
        return Boxes(self.center.to(**fkw), self.size.to(**fkw), self.rotation.to(**fkw), self.valid.to(**kw), validate=False)

    def expand_batch(self, batch: int) -> "Boxes":
        """Unbatched ``(M,)`` -> ``(batch, M)`` (contiguous copies); batched ``(batch, M)`` unchanged."""
        if self.center.dim() == 3:
            if self.center.shape[0] != batch:
                raise ValueError(f"boxes: batch {self.center.shape[0]} does not match the trajectories' batch {batch}")
            return self
        if self.center.dim() != 2:
            raise ValueError(f"boxes: expected shape (M,) or (B, M), got {tuple(self.batch_shape)} + (M,)")
        def rep(t: torch.Tensor) -> torch.Tensor:
            return t.unsqueeze(0).expand(batch, *t.shape).contiguous()
        return Boxes(rep(self.center), rep(self.size), rep(self.rotation), rep(self.valid), validate=False)

    def select(self, index: torch.Tensor | slice | int) -> "Boxes":
        """Index the leading (batch) dims: ``boxes.select(0)`` is the first sample's set."""
        return Boxes(self.center[index], self.size[index], self.rotation[index], self.valid[index], validate=False)

    def compact(self) -> "Boxes":
        """Unbatched only: drop the invalid slots."""
        if self.center.dim() != 2:
            raise ValueError("compact: only for an unbatched Boxes (M,)")
        v = self.valid
        return Boxes(self.center[v], self.size[v], self.rotation[v], self.valid[v], validate=False)

    def transform(self, R: torch.Tensor, t: torch.Tensor) -> "Boxes":
        """Apply the rigid transform ``x -> R x + t`` (``R (3,3)`` a rotation, ``t (3,)`` metres) to every box."""
        check_tensor("R", R, (3, 3))
        check_tensor("t", t, (3,))
        check_same_device(boxes=self.center, R=R, t=t)
        return Boxes(self.center @ R.T + t, self.size, R @ self.rotation, self.valid, validate=False)

    def __repr__(self) -> str:
        return f"Boxes(batch_shape={tuple(self.batch_shape)}, M={self.num_boxes}, valid={int(self.valid.sum())}, dtype={self.dtype}, device={self.device})"
