"""Tasks: which object moves from which support surface to which, resting poses, and the prompt.

All poses are in the room frame (see :mod:`.kitchen_layout`). An object rests on its bottom
face: its centre is ``surface height + size_z / 2`` and its rotation is a yaw about +z.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .boxcheck import box_separation
from .kitchen_layout import Layout, Support
from .objects import CATEGORIES, CategorySpec, sample_size

__all__ = ["Task", "sample_task", "rest_pose", "rest_is_clear", "yaw_matrix", "PROMPT_TEMPLATES"]

#: Prompt templates; ``{obj}``, ``{src}``, ``{dst}``, ``{prep}`` (on / into) are filled in.
PROMPT_TEMPLATES = (
    "put the {obj} from {src} {prep} {dst}",
    "move the {obj} to {dst}",
    "take the {obj} off {src} and place it {prep} {dst}",
    "pick up the {obj} on {src} and set it down {prep} {dst}",
    "could you put the {obj} {prep} {dst}",
    "place the {obj} {prep} {dst}",
    "grab the {obj} from {src} and put it {prep} {dst}",
    "transfer the {obj} from {src} to {dst}",
)
#: Templates for a move between two spots of surfaces with the same description.
SAME_SURFACE_TEMPLATES = (
    "move the {obj} to another spot on {dst}",
    "put the {obj} somewhere else on {dst}",
    "carry the {obj} over to the other end of {dst}",
)
POUR_TEMPLATES = (
    "pour out the {obj} over the sink, then put it {prep} {dst}",
    "empty the {obj} into the sink and leave it {prep} {dst}",
    "tip the {obj} out over the sink and set it {prep} {dst}",
)

# support kinds each motion class may rest on (pans go on stoves, not into upper cabinets, ...)
_ALLOWED = {
    "counter": None,
    "island": None,
    "table": None,
    "stove": {"pan", "pot"},
    "sink": {"mug", "cup", "glass", "bowl", "plate", "knife", "spatula", "pot", "pan", "jar", "bottle"},
    "cabinet": {"mug", "cup", "glass", "bowl", "plate", "jar", "bottle", "cereal_box"},
    "shelf": {"mug", "cup", "glass", "bowl", "plate", "jar", "bottle", "cereal_box", "pot", "cutting_board"},
    "wall_shelf": {"mug", "cup", "glass", "bowl", "jar", "bottle", "cereal_box"},
}
_REST_CLEARANCE = 0.01   # other fixtures at least this far from the resting box (metres)
_REST_PENETRATION = 0.002  # the support may be touched, nothing penetrated by more than this


@dataclass
class Task:
    """One pick-and-place task (room frame, metres, radians): the object (category, mesh id, full
    ``size (3,)``), its source and target supports with resting centres and yaws, an optional sink
    to pour over on the way, and the instruction text."""

    category: str
    mesh_id: str
    size: np.ndarray
    source: Support
    target: Support
    start: np.ndarray     # (3,) resting centre
    start_yaw: float
    goal: np.ndarray      # (3,)
    goal_yaw: float
    pour_over: Support | None
    prompt: str


def yaw_matrix(yaw: float) -> np.ndarray:
    """Rotation ``(3, 3)`` about +z by ``yaw`` radians (numpy twin of ``geometry.rotation_z``)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _allowed(spec: CategorySpec, sup: Support, size: np.ndarray, margin: float) -> bool:
    allowed = _ALLOWED.get(sup.kind)
    if allowed is not None and spec.name not in allowed:
        return False
    need = size[2] + 0.12 if sup.approach == "front" else 0.0  # room to lift inside a shelf
    fits = 2 * min(sup.half) >= min(size[:2]) + 2 * margin and 2 * max(sup.half) >= max(size[:2]) + 2 * margin
    return sup.clear_height >= need and fits


def rest_pose(sup: Support, size: np.ndarray, yaw: float, rng: np.random.Generator, *, margin: float) -> np.ndarray | None:
    """A resting centre ``(3,)`` inside ``sup``'s rectangle, the rotated footprint ``margin`` m from its edges."""
    rel = yaw - sup.yaw
    ex = abs(np.cos(rel)) * size[0] / 2 + abs(np.sin(rel)) * size[1] / 2
    ey = abs(np.sin(rel)) * size[0] / 2 + abs(np.cos(rel)) * size[1] / 2
    room = sup.half - np.array([ex, ey]) - margin
    if (room < 0).any():
        return None
    room = room * 0.999
    u, v = rng.uniform(-room, room)
    c, s = np.cos(sup.yaw), np.sin(sup.yaw)
    xy = sup.center[:2] + u * np.array([c, s]) + v * np.array([-s, c])
    return np.array([xy[0], xy[1], sup.center[2] + size[2] / 2])


def rest_is_clear(center: np.ndarray, size: np.ndarray, yaw: float, fx_center: np.ndarray, fx_half: np.ndarray, fx_rot: np.ndarray) -> bool:
    """The resting box penetrates nothing by > 2 mm and keeps 1 cm from every fixture not under it."""
    sep = box_separation(center[None], size[None] / 2, yaw_matrix(yaw)[None], fx_center, fx_half, fx_rot)[0]
    bottom = center[2] - size[2] / 2
    fx_top = fx_center[:, 2] + np.einsum("mj,mj->m", np.abs(fx_rot[:, 2, :]), fx_half)
    under = np.abs(fx_top - bottom) < 3e-3
    return bool((sep >= -_REST_PENETRATION).all() and (sep[~under] >= _REST_CLEARANCE).all())


def _phrase(name: str) -> str:
    return name.replace("_", " ")


def sample_task(layout: Layout, fixtures: tuple[np.ndarray, np.ndarray, np.ndarray], rng: np.random.Generator,
                *, pour_probability: float = 0.15) -> Task | None:
    """One random task in ``layout`` (``fixtures = (centers, half extents, rotations)``), or ``None``."""
    names = sorted(CATEGORIES)
    spec = CATEGORIES[names[int(rng.integers(len(names)))]]
    size = sample_size(spec, rng)
    margin = 0.07 if spec.motion != "flat" else 0.06
    ok = [s for s in layout.supports if _allowed(spec, s, size, margin)]
    kinds = sorted({s.kind for s in ok})
    if len(ok) < 2:
        return None
    src, dst = None, None
    for _ in range(4):  # a kind first (so that many cabinet bays do not dominate), then a surface of it
        k_src, k_dst = kinds[int(rng.integers(len(kinds)))], kinds[int(rng.integers(len(kinds)))]
        pick = [s for s in ok if s.kind == k_src]
        pick2 = [s for s in ok if s.kind == k_dst]
        src, dst = pick[int(rng.integers(len(pick)))], pick2[int(rng.integers(len(pick2)))]
        if src is not dst:
            break
    if src is dst:
        return None
    poses = []
    for sup in (src, dst):
        yaw = sup.yaw + (rng.uniform(-np.pi, np.pi) if spec.motion != "elongated" else rng.uniform(-0.6, 0.6))
        c = rest_pose(sup, size, yaw, rng, margin=margin)
        if c is None:  # snap to the rectangle's axes (plus a little noise) so that large objects fit
            yaw = sup.yaw + 0.5 * np.pi * int(rng.integers(4)) + rng.uniform(-0.08, 0.08)
            c = rest_pose(sup, size, yaw, rng, margin=margin)
        if c is None or not rest_is_clear(c, size, yaw, *fixtures):
            return None
        poses.append((c, float(yaw)))
    if np.linalg.norm(poses[0][0][:2] - poses[1][0][:2]) < 0.4:
        return None
    pour = None
    sinks = [s for s in layout.supports if s.kind == "sink"]
    if spec.motion == "pourable" and sinks and src.kind != "sink" and dst.kind != "sink" and rng.random() < pour_probability * 4:
        pour = sinks[0]
    obj = _phrase(spec.name)
    if pour is not None:
        template = POUR_TEMPLATES[int(rng.integers(len(POUR_TEMPLATES)))]
    elif src.phrase == dst.phrase:
        template = SAME_SURFACE_TEMPLATES[int(rng.integers(len(SAME_SURFACE_TEMPLATES)))]
    else:
        template = PROMPT_TEMPLATES[int(rng.integers(len(PROMPT_TEMPLATES)))]
    prompt = template.format(obj=obj, src=src.phrase, dst=dst.phrase, prep=dst.preposition)
    return Task(spec.name, f"{spec.name}/primitive_v1", size, src, dst, poses[0][0], poses[0][1], poses[1][0], poses[1][1], pour, prompt)
