"""Random scenes and trajectories shared by the cost tests (not a test module)."""

from __future__ import annotations

import torch

from egoflow_warp import Boxes
from egoflow_warp.geometry import matrix_to_rot6d, quaternion_to_matrix


def generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def random_rotations(shape, gen: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    return quaternion_to_matrix(torch.randn(*shape, 4, generator=gen, dtype=dtype))


def random_boxes(batch: tuple, M: int, gen: torch.Generator, dtype=torch.float64, p_valid: float = 0.75) -> Boxes:
    """Rotated boxes, centres in [-1, 1]^3, full sizes in [0.2, 1.0], ~``p_valid`` of them valid."""
    center = torch.rand(*batch, M, 3, generator=gen, dtype=dtype) * 2 - 1
    size = torch.rand(*batch, M, 3, generator=gen, dtype=dtype) * 0.8 + 0.2
    valid = torch.rand(*batch, M, generator=gen) < p_valid
    return Boxes(center, size, random_rotations((*batch, M), gen, dtype), valid)


def feature_points(boxes: Boxes, P: int, gen: torch.Generator) -> torch.Tensor:
    """``(B, P, 3)`` world points near box ``k = p % M`` of each sample: every box-frame
    coordinate is drawn from {-h, +h (on the surface), inside, outside}, so the set covers faces,
    edges, corners, the inside and the outside."""
    B, M = boxes.center.shape[:2]
    k = torch.arange(P) % M
    h = boxes.half_extents[:, k]  # (B, P, 3)
    choice = torch.randint(0, 4, (B, P, 3), generator=gen)
    u = torch.rand(B, P, 3, generator=gen, dtype=h.dtype)
    coord = torch.where(choice == 0, -h, torch.where(choice == 1, h, torch.where(choice == 2, (2 * u - 1) * h, (1 + u) * h * torch.sign(u - 0.5))))
    return boxes.center[:, k] + (boxes.rotation[:, k] @ coord[..., None]).squeeze(-1)


def random_traj(B: int, T: int, gen: torch.Generator, dtype=torch.float64, *, step: float = 0.03) -> torch.Tensor:
    """``(B, T, 9)``: a random walk through the box region, r6 = smoothly varying rotations plus
    noise (not normalised, like a flow model's output)."""
    p = torch.rand(B, 1, 3, generator=gen, dtype=dtype) * 1.6 - 0.8 + torch.cumsum(torch.randn(B, T, 3, generator=gen, dtype=dtype) * step, 1)
    q = torch.randn(B, 1, 4, generator=gen, dtype=dtype) + torch.cumsum(torch.randn(B, T, 4, generator=gen, dtype=dtype) * 0.05, 1)
    r6 = matrix_to_rot6d(quaternion_to_matrix(q)) * (1 + 0.1 * torch.rand(B, T, 1, generator=gen, dtype=dtype))
    r6 = r6 + 0.02 * torch.randn(B, T, 6, generator=gen, dtype=dtype)
    return torch.cat([p, r6], -1)
