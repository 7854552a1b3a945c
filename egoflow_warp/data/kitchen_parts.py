"""Building blocks of procedural kitchens: fixture/support records and cabinet-module builders.

Modules are built in a wall frame ``(u along the wall, v out of the wall, z up)`` by
:class:`WallFrame` and emitted as yaw-rotated room-frame :class:`Fixture` boxes plus the
:class:`Support` rectangles objects can rest on. :mod:`.kitchen_layout` assembles rooms.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Fixture", "Support", "Layout", "WallFrame", "WALL_HEIGHT", "WALL_THICKNESS", "APPLIANCES", "add_drawers", "add_doors",
           "add_sink", "add_oven", "add_appliance", "add_open_shell", "add_upper_cabinets"]

WALL_HEIGHT = 2.6
WALL_THICKNESS = 0.1


@dataclass
class Fixture:
    """A box: ``center (3,)``, full ``size (3,)``, rotated by ``yaw`` about +z (room frame)."""

    name: str
    kind: str
    center: np.ndarray
    size: np.ndarray
    yaw: float


@dataclass
class Support:
    """A horizontal rectangle objects can rest on.

    ``center (3,)`` (z = surface height), ``yaw`` of the rectangle, ``half (2,)`` its half extents
    along its local x/y; ``clear_height``: free space above the surface (``inf`` when open);
    ``approach``: ``"top"`` (reach from above) or ``"front"`` (slide in/out horizontally along
    ``front (2,)``, the unit direction out of the fixture); ``exit_distance``: how far from the
    rectangle's centre along ``front`` the fixture ends.
    """

    name: str
    phrase: str
    preposition: str
    kind: str
    center: np.ndarray
    yaw: float
    half: np.ndarray
    clear_height: float
    approach: str
    front: np.ndarray
    exit_distance: float


@dataclass
class Layout:
    """A room under construction (room frame, metres): its style, interior ``width x depth``,
    worktop height, and the fixtures and supports added so far."""

    style: str
    width: float
    depth: float
    counter_height: float
    fixtures: list[Fixture] = field(default_factory=list)
    supports: list[Support] = field(default_factory=list)


class WallFrame:
    """Maps wall-frame boxes ``[u0, u1] x [v0, v1] x [z0, z1]`` to room-frame fixtures."""

    def __init__(self, layout: Layout, origin: tuple[float, float], yaw: float, tag: str) -> None:
        self.layout, self.origin, self.yaw, self.tag = layout, np.asarray(origin, float), yaw, tag
        self.t = np.array([np.cos(yaw), np.sin(yaw)])
        self.n = np.array([-np.sin(yaw), np.cos(yaw)])

    def point(self, u: float, v: float) -> np.ndarray:
        return self.origin + u * self.t + v * self.n

    def box(self, name: str, kind: str, u0: float, u1: float, v0: float, v1: float, z0: float, z1: float) -> None:
        c = self.point((u0 + u1) / 2, (v0 + v1) / 2)
        self.layout.fixtures.append(
            Fixture(f"{self.tag}/{name}", kind, np.array([c[0], c[1], (z0 + z1) / 2]), np.array([u1 - u0, v1 - v0, z1 - z0]), self.yaw)
        )

    def support(self, name: str, phrase: str, prep: str, kind: str, u0: float, u1: float, v0: float, v1: float, z: float,
                clear: float, approach: str, v_front: float) -> None:
        c = self.point((u0 + u1) / 2, (v0 + v1) / 2)
        self.layout.supports.append(Support(
            f"{self.tag}/{name}", phrase, prep, kind, np.array([c[0], c[1], z]), self.yaw,
            np.array([(u1 - u0) / 2, (v1 - v0) / 2]), clear, approach, self.n.copy(), v_front - (v0 + v1) / 2))


# ---------------------------------------------------------------------------------- modules
def add_drawers(f: WallFrame, name: str, u0: float, u1: float, hc: float, rng: np.random.Generator) -> None:
    n = int(rng.integers(2, 4))
    edges = np.linspace(0.12, hc - 0.06, n + 1)
    for k in range(n):
        f.box(f"{name}/drawer_{k}", "drawer_front", u0 + 0.005, u1 - 0.005, 0.58, 0.60, edges[k] + 0.004, edges[k + 1] - 0.004)
    if rng.random() < 0.6:  # handle on the top drawer
        um = (u0 + u1) / 2
        f.box(f"{name}/handle", "handle", um - 0.08, um + 0.08, 0.60, 0.62, edges[-1] - 0.06, edges[-1] - 0.04)


def add_doors(f: WallFrame, name: str, u0: float, u1: float, hc: float, rng: np.random.Generator) -> None:
    um = (u0 + u1) / 2
    if u1 - u0 < 0.7:
        f.box(f"{name}/door", "door_front", u0 + 0.005, u1 - 0.005, 0.58, 0.60, 0.12, hc - 0.06)
        return
    f.box(f"{name}/door_l", "door_front", u0 + 0.005, um - 0.003, 0.58, 0.60, 0.12, hc - 0.06)
    f.box(f"{name}/door_r", "door_front", um + 0.003, u1 - 0.005, 0.58, 0.60, 0.12, hc - 0.06)


def add_sink(f: WallFrame, name: str, u0: float, u1: float, hc: float) -> None:
    zb = hc - 0.26
    f.box(f"{name}/body", "base_cabinet", u0, u1, 0.0, 0.58, 0.1, zb)
    f.box(f"{name}/basin_bottom", "sink", u0 + 0.08, u1 - 0.08, 0.08, 0.52, zb, zb + 0.02)
    f.box(f"{name}/basin_left", "sink", u0 + 0.08, u0 + 0.10, 0.08, 0.52, zb + 0.02, hc - 0.04)
    f.box(f"{name}/basin_right", "sink", u1 - 0.10, u1 - 0.08, 0.08, 0.52, zb + 0.02, hc - 0.04)
    f.box(f"{name}/basin_back", "sink", u0 + 0.10, u1 - 0.10, 0.08, 0.10, zb + 0.02, hc - 0.04)
    f.box(f"{name}/basin_front", "sink", u0 + 0.10, u1 - 0.10, 0.50, 0.52, zb + 0.02, hc - 0.04)
    f.box(f"{name}/door", "door_front", u0 + 0.005, u1 - 0.005, 0.58, 0.60, 0.12, zb - 0.01)
    um = (u0 + u1) / 2
    f.box(f"{name}/faucet", "faucet", um - 0.02, um + 0.02, 0.02, 0.06, hc, hc + 0.30)
    f.box(f"{name}/spout", "faucet", um - 0.015, um + 0.015, 0.06, 0.20, hc + 0.26, hc + 0.30)
    f.support(f"{name}/basin", "the sink", "into", "sink", u0 + 0.10, u1 - 0.10, 0.26, 0.50, zb + 0.02, np.inf, "top", 0.5)


def add_oven(f: WallFrame, name: str, u0: float, u1: float, hc: float) -> None:
    f.box(f"{name}/oven", "oven", u0, u1, 0.0, 0.58, 0.1, hc - 0.04)
    f.box(f"{name}/oven_door", "oven_door", u0 + 0.01, u1 - 0.01, 0.58, 0.60, 0.15, hc - 0.16)
    f.box(f"{name}/oven_handle", "handle", u0 + 0.08, u1 - 0.08, 0.60, 0.63, hc - 0.14, hc - 0.12)
    f.box(f"{name}/cooktop", "cooktop", u0 + 0.03, u1 - 0.03, 0.05, 0.55, hc, hc + 0.01)
    f.support(f"{name}/cooktop", "the stove", "on", "stove", u0 + 0.03, u1 - 0.03, 0.05, 0.55, hc + 0.01, np.inf, "top", 0.6)
    f.box(f"{name}/hood", "hood", u0, u1, 0.0, 0.48, hc + 0.68, hc + 0.98)


#: countertop appliances: name -> (min size, max size) full extents (along wall, depth, height), metres
APPLIANCES = {
    "microwave": ((0.44, 0.34, 0.26), (0.50, 0.40, 0.30)),
    "coffee_machine": ((0.22, 0.30, 0.34), (0.28, 0.38, 0.42)),
    "kettle": ((0.17, 0.17, 0.21), (0.22, 0.22, 0.27)),
    "toaster": ((0.27, 0.17, 0.18), (0.32, 0.20, 0.21)),
    "knife_block": ((0.10, 0.15, 0.22), (0.12, 0.20, 0.26)),
}


def add_appliance(f: WallFrame, name: str, a: float, b: float, hc: float, rng: np.random.Generator) -> None:
    """One appliance standing on the countertop near the wall, small ones slightly turned."""
    kinds = sorted(APPLIANCES)
    kind = kinds[int(rng.integers(len(kinds)))]
    su, sv, sz = rng.uniform(*APPLIANCES[kind])
    turn = rng.uniform(-0.35, 0.35) if su < 0.3 else 0.0
    reach = 0.5 * (abs(np.cos(turn)) * su + abs(np.sin(turn)) * sv), 0.5 * (abs(np.sin(turn)) * su + abs(np.cos(turn)) * sv)
    u = rng.uniform(a + reach[0] + 0.02, b - reach[0] - 0.02)
    v = reach[1] + 0.02
    c = f.point(u, v)
    f.layout.fixtures.append(Fixture(f"{f.tag}/{name}", kind, np.array([c[0], c[1], hc + sz / 2]), np.array([su, sv, sz]), f.yaw + turn))


def add_open_shell(f: WallFrame, name: str, kind: str, phrase: str, u0: float, u1: float, depth: float, z0: float, z1: float,
                   boards: list[float], names: list[str]) -> None:
    """An open-front shelving shell: two sides, a back and a board at each height of ``boards``.

    Every board but the top one carries a support named ``phrase.format(level=names[k])``, reached
    from the front, with the free height up to the next board as its clearance (the top board is
    the shell's lid).
    """
    t = 0.02
    f.box(f"{name}/side_l", f"{kind}_side", u0, u0 + t, 0.0, depth, z0, z1)
    f.box(f"{name}/side_r", f"{kind}_side", u1 - t, u1, 0.0, depth, z0, z1)
    f.box(f"{name}/back", f"{kind}_back", u0 + t, u1 - t, 0.0, 0.01, z0, z1)
    for k, zb in enumerate(boards):
        f.box(f"{name}/board_{k}", "shelf_board", u0 + t, u1 - t, 0.01, depth, zb, zb + t)
    for k, (zb, above) in enumerate(zip(boards[:-1], boards[1:])):
        f.support(f"{name}/level_{k}", phrase.format(level=names[k]), "on" if kind == "shelf" else "into", kind,
                  u0 + t, u1 - t, 0.01, depth, zb + t, above - (zb + t), "front", depth)


def add_upper_cabinets(f: WallFrame, name: str, u0: float, u1: float, hc: float, rng: np.random.Generator) -> None:
    """A row of open-front wall cabinets: one back, full-width boards, a side panel between bays."""
    zb = hc + rng.uniform(0.52, 0.6)
    zt = min(zb + 0.72, WALL_HEIGHT - 0.05)
    depth, t = rng.uniform(0.32, 0.37), 0.02
    zs = (zb + zt) / 2 + rng.uniform(-0.05, 0.05)
    n = max(1, int(round((u1 - u0) / 0.9)))
    edges = np.linspace(u0, u1, n + 1)
    f.box(f"{name}/back", "cabinet_back", u0, u1, 0.0, 0.01, zb, zt)
    for k, z in enumerate((zb, zs, zt - t)):
        f.box(f"{name}/board_{k}", "shelf_board", u0, u1, 0.01, depth, z, z + t)
    for k, e in enumerate(edges):
        a, b = (e, e + t) if k == 0 else ((e - t, e) if k == n else (e - t / 2, e + t / 2))
        f.box(f"{name}/side_{k}", "cabinet_side", a, b, 0.01, depth, zb + t, zt - t)
    for k in range(n):
        a, b = edges[k] + t, edges[k + 1] - t
        f.support(f"{name}/bay_{k}/lower", "the lower shelf of the upper cabinet", "into", "cabinet", a, b, 0.01, depth,
                  zb + t, zs - zb - t, "front", depth)
        f.support(f"{name}/bay_{k}/upper", "the top shelf of the upper cabinet", "into", "cabinet", a, b, 0.01, depth,
                  zs + t, zt - t - zs - t, "front", depth)
