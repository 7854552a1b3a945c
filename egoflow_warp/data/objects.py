"""Object categories of the synthetic benchmark: size ranges, rotation behaviour, simple meshes.

An object is represented by its box (``size`` = full extents in the object frame, z = up when
resting) for every collision test; its mesh is a simple primitive model rebuilt
deterministically from ``(mesh_id, size)`` by :func:`category_mesh` (nothing is stored on disk).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CategorySpec", "CATEGORIES", "sample_size", "category_mesh"]


@dataclass(frozen=True)
class CategorySpec:
    """``size_min/size_max``: full extents (x, y, z) ranges in metres. ``motion``: how it rotates:

    * ``"upright"``  — stays upright (liquids), yaw changes, at most a few degrees of tilt;
    * ``"pourable"`` — upright, and pouring tasks tilt it over a container;
    * ``"flat"``     — stays horizontal, yaw changes, a small roll/pitch wobble;
    * ``"elongated"``— horizontal, large yaw changes (a knife turned while carried).
    """

    name: str
    size_min: tuple[float, float, float]
    size_max: tuple[float, float, float]
    motion: str
    shape: str  # primitive used for the mesh: cylinder | box | dish | pan | mug
    square_footprint: bool = False


CATEGORIES: dict[str, CategorySpec] = {
    c.name: c
    for c in (
        CategorySpec("mug", (0.11, 0.08, 0.09), (0.13, 0.10, 0.11), "upright", "mug"),
        CategorySpec("cup", (0.07, 0.07, 0.08), (0.09, 0.09, 0.11), "upright", "cylinder", True),
        CategorySpec("glass", (0.06, 0.06, 0.10), (0.08, 0.08, 0.15), "pourable", "cylinder", True),
        CategorySpec("bottle", (0.06, 0.06, 0.22), (0.09, 0.09, 0.31), "pourable", "cylinder", True),
        CategorySpec("jar", (0.08, 0.08, 0.10), (0.11, 0.11, 0.16), "upright", "cylinder", True),
        CategorySpec("bowl", (0.13, 0.13, 0.055), (0.20, 0.20, 0.09), "upright", "dish", True),
        CategorySpec("plate", (0.20, 0.20, 0.02), (0.27, 0.27, 0.03), "flat", "dish", True),
        CategorySpec("knife", (0.20, 0.022, 0.015), (0.30, 0.03, 0.02), "elongated", "box"),
        CategorySpec("spatula", (0.26, 0.06, 0.02), (0.33, 0.08, 0.03), "elongated", "box"),
        CategorySpec("cutting_board", (0.30, 0.20, 0.015), (0.40, 0.28, 0.025), "flat", "box"),
        CategorySpec("pan", (0.40, 0.22, 0.05), (0.48, 0.28, 0.07), "flat", "pan"),
        CategorySpec("pot", (0.22, 0.20, 0.12), (0.30, 0.26, 0.18), "upright", "cylinder"),
        CategorySpec("cereal_box", (0.19, 0.07, 0.26), (0.23, 0.09, 0.31), "upright", "box"),
    )
}


def sample_size(spec: CategorySpec, rng: np.random.Generator) -> np.ndarray:
    """A size ``(3,)`` uniformly in the category's ranges (square footprint kept square)."""
    size = rng.uniform(spec.size_min, spec.size_max)
    if spec.square_footprint:
        size[1] = size[0]
    return size


def category_mesh(mesh_id: str, size: np.ndarray):
    """A simple watertight-ish primitive mesh (``trimesh.Trimesh``) filling the box ``size`` (3,).

    ``mesh_id`` is ``"<category>/primitive_v1"``; the mesh is centred on the box centre with z up.
    """
    import trimesh

    category = mesh_id.split("/")[0]
    if category not in CATEGORIES:
        raise ValueError(f"mesh_id: unknown category {category!r} in {mesh_id!r}; known: {sorted(CATEGORIES)}")
    sx, sy, sz = (float(v) for v in size)
    shape = CATEGORIES[category].shape
    if shape == "box":
        return trimesh.creation.box(extents=(sx, sy, sz))
    if shape in ("cylinder", "dish"):
        cyl = trimesh.creation.cylinder(radius=0.5, height=sz, sections=24)
        cyl.apply_scale((sx, sy, 1.0))
        return cyl
    if shape == "mug":
        body_d = sy
        body = trimesh.creation.cylinder(radius=body_d / 2, height=sz, sections=24)
        body.apply_translation((-(sx - body_d) / 2, 0, 0))
        handle = trimesh.creation.box(extents=(sx - body_d, 0.012, sz * 0.6))
        handle.apply_translation((body_d / 2, 0, 0))  # spans [-sx/2 + body_d, sx/2]
        return trimesh.util.concatenate([body, handle])
    if shape == "pan":
        pan_d = sy
        dish = trimesh.creation.cylinder(radius=pan_d / 2, height=sz, sections=24)
        dish.apply_translation((-sx / 2 + pan_d / 2, 0, 0))
        handle_len = sx - pan_d
        handle = trimesh.creation.box(extents=(handle_len, 0.03, 0.02))
        handle.apply_translation((sx / 2 - handle_len / 2, 0, sz / 2 - 0.01))
        return trimesh.util.concatenate([dish, handle])
    raise AssertionError(f"unhandled shape {shape}")
