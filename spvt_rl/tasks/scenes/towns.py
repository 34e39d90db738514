"""Lane world (CARLA stand-in): four towns with different road layouts, markings and props.

The car drives in the right-hand lane (3.5 m wide, centre at y = 0) of a straight road along +x.
Town 1 "suburb": dashed white centre line, grass verges, houses with gable roofs, many trees.
Town 2 "downtown": double solid yellow centre line, parking strip, tall buildings close to the
kerb, street lamps, no trees.
Town 3 "avenue": two lanes per direction (dashed white lane line to the left, a raised median
with tall palms beyond), shops set back behind wide pavements.
Town 4 "rural": dashed yellow centre line, gravel shoulders, guard rail, fields, sparse trees.

omega varies the asphalt (three textures, brightness), paint brightness (worn to fresh), verge /
field and pavement tones, building tints, and shows parked and oncoming cars, a car ahead,
pedestrians, road patches (oil, repairs, tree shadows) and bins / cones.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from spvt_rl.tasks.render import CameraMount, Frames, Lighting
from spvt_rl.tasks.scenes.mjcf import MeshBatch, Mjcf
from spvt_rl.tasks.scenes.path import PathScene, PropSlot, lerp, pick

LANE = 3.5  # lane width [m]
HALF = LANE / 2
START, END = -300.0, 1400.0  # road extent along x [m]
WRAP = 300.0  # the camera's x stays in [0, WRAP)
NEAR, FAR = -30.0, WRAP + 450.0  # where buildings, trees and markings are built
ROAD_MATS = ("asphalt_fine", "asphalt_worn", "asphalt_patched")
CAR_COLOURS = [
    (0.8, 0.1, 0.1), (0.1, 0.2, 0.6), (0.9, 0.9, 0.9), (0.1, 0.1, 0.1),
    (0.6, 0.6, 0.6), (0.9, 0.75, 0.1), (0.2, 0.45, 0.25),
]  # fmt: skip
PEOPLE_COLOURS = [(0.2, 0.2, 0.5), (0.6, 0.2, 0.2), (0.3, 0.3, 0.3), (0.8, 0.7, 0.5)]


@dataclass(frozen=True)
class TownSpec:
    """Layout and palette of one town."""

    name: str
    centre_line: str  # "dashed_white" | "double_yellow" | "dashed_yellow"
    left_width: float  # paved width to the left of the lane centre line [m]
    right_paved: float  # paved width right of the right edge line (parking / shoulder) [m]
    kerb: bool
    pavement: float  # pavement (sidewalk) width [m]
    verge: tuple[float, float, float]  # ground colour beyond the road
    buildings: tuple[tuple[float, float, float], ...]  # wall colours
    building_height: tuple[float, float]
    building_setback: tuple[float, float]  # distance from the road edge [m]
    building_gap: tuple[float, float]  # along-road gaps between buildings [m]
    roofs: bool
    tree_spacing: float  # 0: no trees
    palms: bool = False
    lamps: bool = False
    guard_rail: bool = False
    median: bool = False
    seed: int = 0


TOWNS = (
    TownSpec("suburb", "dashed_white", LANE + 0.3, 0.4, True, 2.0, (0.3, 0.45, 0.2),
             ((0.85, 0.8, 0.7), (0.7, 0.55, 0.45), (0.9, 0.9, 0.85), (0.6, 0.65, 0.7)),
             (4.0, 7.0), (6.0, 14.0), (6.0, 14.0), True, 14.0, seed=1),
    TownSpec("downtown", "double_yellow", LANE + 0.3, 2.5, True, 3.0, (0.55, 0.55, 0.53),
             ((0.5, 0.5, 0.52), (0.35, 0.4, 0.45), (0.65, 0.6, 0.55), (0.3, 0.3, 0.32)),
             (12.0, 40.0), (0.5, 1.5), (0.5, 3.0), False, 0.0, lamps=True, seed=2),
    TownSpec("avenue", "dashed_white", 2 * LANE + 0.3, 0.6, True, 5.0, (0.5, 0.5, 0.48),
             ((0.8, 0.7, 0.55), (0.85, 0.85, 0.8), (0.6, 0.45, 0.35), (0.7, 0.75, 0.8)),
             (6.0, 15.0), (3.0, 8.0), (2.0, 10.0), False, 18.0, palms=True, lamps=True,
             median=True, seed=3),
    TownSpec("rural", "dashed_yellow", LANE + 0.3, 1.2, False, 0.0, (0.45, 0.5, 0.25),
             ((0.6, 0.5, 0.4), (0.75, 0.7, 0.6)),
             (4.0, 8.0), (25.0, 60.0), (40.0, 120.0), True, 45.0, guard_rail=True, seed=4),
)  # fmt: skip


def _car(b: MeshBatch, dark: MeshBatch, length: float = 4.4) -> None:
    half = length / 2
    b.box((-half, -0.9, 0.3), (half, 0.9, 1.0))
    b.box((-half * 0.5, -0.8, 1.0), (half * 0.45, 0.8, 1.5))
    dark.box((-half + 0.4, -0.92, 0.0), (half - 0.4, 0.92, 0.35))


def build_town_xml(spec: TownSpec) -> str:
    m = Mjcf.scene(f"town_{spec.name}", "towns", near=0.1, far=3000.0, extent=500.0)
    rng = np.random.default_rng(spec.seed)
    xs = [START, END]
    right_edge = -HALF  # right edge line
    road_right = right_edge - spec.right_paved
    road_left = HALF + spec.left_width

    # ground and road surface
    m.batch("verge", material="verge").grid([-2000.0, 3000.0], [-2000.0, road_right - 6.0,
            road_left + 6.0, 2000.0], -0.01, tex_size=4.0)  # fmt: skip
    m.batch("road", material="asphalt_fine").strip(xs, road_right, road_left, 0.0)
    paint = m.batch("paint", (1, 1, 1, 1))
    yellow = m.batch("yellow", (0.9, 0.72, 0.1, 1))
    paint.strip(xs, right_edge - 0.15, right_edge, 0.01)
    paint.strip(xs, road_left - 0.35, road_left - 0.2, 0.01)
    centre = HALF
    if spec.centre_line == "double_yellow":
        yellow.strip(xs, centre - 0.2, centre - 0.08, 0.01)
        yellow.strip(xs, centre + 0.08, centre + 0.2, 0.01)
    else:
        target = yellow if spec.centre_line == "dashed_yellow" else paint
        for x in np.arange(NEAR, FAR, 9.0):
            target.grid([x, x + 3.0], [centre - 0.07, centre + 0.07], 0.01)
    if spec.median:  # far lane line of the second lane, then the median kerb
        for x in np.arange(NEAR, FAR, 9.0):
            paint.grid([x, x + 3.0], [centre + LANE - 0.07, centre + LANE + 0.07], 0.01)
    if spec.right_paved > 1.5:  # parking bays
        for x in np.arange(NEAR, FAR, 6.0):
            paint.grid([x, x + 0.15], [road_right, road_right + 0.6], 0.01)

    # kerbs, pavements, median, guard rail
    kerb = m.batch("kerb", (0.7, 0.7, 0.68, 1))
    pave = m.batch("pavement", material="pavement")
    if spec.kerb:
        kerb.box((START, road_right - 0.2, 0.0), (END, road_right, 0.15))
        kerb.box((START, road_left, 0.0), (END, road_left + 0.2, 0.15))
        if spec.pavement > 0:
            pave.strip(xs, road_right - 0.2 - spec.pavement, road_right - 0.2, 0.15)
            pave.strip(xs, road_left + 0.2, road_left + 0.2 + spec.pavement, 0.15)
    if spec.guard_rail:
        rail = m.batch("rail", (0.75, 0.75, 0.78, 1))
        rail.box((START, road_right - 0.5, 0.5), (END, road_right - 0.4, 0.8))
        for x in np.arange(NEAR, FAR, 4.0):
            rail.box((x, road_right - 0.45, 0.0), (x + 0.12, road_right - 0.35, 0.6))
    edge_r = road_right - 0.2 - spec.pavement
    edge_l = road_left + 0.2 + spec.pavement

    # buildings along both sides
    walls = [m.batch(f"walls{k}", (*c, 1)) for k, c in enumerate(spec.buildings)]
    roofs = m.batch("roofs", (0.45, 0.25, 0.2, 1))
    for side, edge in ((-1, edge_r), (1, edge_l)):
        x = NEAR - 20 * rng.random()
        while x < FAR:
            width = float(rng.uniform(8.0, 20.0))
            depth = float(rng.uniform(8.0, 14.0))
            height = float(rng.uniform(*spec.building_height))
            setback = float(rng.uniform(*spec.building_setback))
            y_near = edge + side * setback
            y0, y1 = sorted((y_near, y_near + side * depth))
            walls[int(rng.integers(len(walls)))].box((x, y0, 0.0), (x + width, y1, height))
            if spec.roofs:
                roofs.roof(((2 * x + width) / 2, (y0 + y1) / 2, height), width / 2,
                           (y1 - y0) / 2, 2.5)  # fmt: skip
            x += width + float(rng.uniform(*spec.building_gap))

    # trees, palms, lamps
    if spec.tree_spacing > 0:
        trunks = m.batch("trunks", (0.35, 0.25, 0.15, 1))
        crowns = m.batch("crowns", (0.2, 0.38, 0.15, 1))
        for side, edge in ((-1, edge_r), (1, edge_l)):
            for x in np.arange(NEAR, FAR, spec.tree_spacing):
                if spec.palms and side == 1:
                    continue
                xt = x + rng.uniform(-2, 2)
                yt = edge + side * (rng.uniform(0.8, 2.0) if spec.pavement else rng.uniform(4, 15))
                h = rng.uniform(2.0, 3.5)
                trunks.cylinder((xt, yt, 0.0), 0.18, h, sides=3)
                r = rng.uniform(1.8, 3.0)
                crowns.ellipsoid((xt, yt, h + r * 0.8), (r, r, r * 0.9), slices=5, stacks=2)
    if spec.median:
        m.batch("median", (0.45, 0.5, 0.35, 1)).box(
            (START, road_left + 0.2, 0.0), (END, road_left + 2.2, 0.2)
        )
    if spec.palms:
        trunks = m.batch("palm_trunks", (0.5, 0.42, 0.3, 1))
        fronds = m.batch("palm_fronds", (0.25, 0.45, 0.2, 1))
        for x in np.arange(NEAR, FAR, 16.0):
            y = road_left + 1.2
            trunks.cylinder((x, y, 0.0), 0.2, 7.0, sides=3)
            fronds.ellipsoid((x, y, 7.2), (2.5, 2.5, 0.8), slices=5, stacks=2)
    if spec.lamps:
        poles = m.batch("lamps", (0.3, 0.3, 0.32, 1))
        for side, edge in ((-1, road_right - 0.6), (1, road_left + 0.6)):
            for x in np.arange(NEAR, FAR, 30.0):
                poles.cylinder((x, edge, 0.0), 0.1, 7.0, sides=3)
                poles.box((x - 0.2, edge - side * 1.5, 6.8), (x + 0.2, edge, 7.0))

    # distractors (built around the origin; see Prop)
    for k in range(4):
        _car(
            m.batch(f"car{k}_body", (0.8, 0.1, 0.1, 1)),
            m.batch(f"car{k}_dark", (0.05, 0.05, 0.06, 1)),
        )
    for k in range(2):
        m.batch(f"person{k}_body", (0.3, 0.3, 0.5, 1)).box((-0.2, -0.25, 0.0), (0.2, 0.25, 1.7))
    for k in range(2):
        m.batch(f"patch{k}_mark", (0.12, 0.12, 0.13, 1)).cylinder(
            (0, 0, 0.012), 1.2 + k, 0.002, sides=7
        )
    for k in range(2):
        m.batch(f"bin{k}_body", (0.2, 0.35, 0.2, 1)).cylinder((0, 0, 0.15), 0.3, 0.9, sides=5)
    return m.xml()


class TownScene(PathScene):
    """Car camera 1.5 m up, 1 m ahead of the reference point, in town `TOWNS[index]`."""

    camera = CameraMount(
        height=1.5, forward=1.0, tilt=0.12, fovy=(40.0, 44.0), jitter=(0.05, 0.015)
    )
    lighting = Lighting(visibility=(60.0, 1200.0))
    wrap = WRAP

    def __init__(self, index: int) -> None:
        if not 0 <= index < len(TOWNS):
            raise ValueError(f"town index {index} out of range 0..{len(TOWNS) - 1}")
        self.spec = TOWNS[index]
        super().__init__()
        self.road = self.geom_ids("road")
        self.road_mats = np.array([self.material_id(n) for n in ROAD_MATS])
        self.paint = self.geom_ids("paint")
        self.yellow = self.geom_ids("yellow", required=False)
        self.m_verge = self.material_id("verge")
        self.m_pave = self.material_id("pavement")
        self.walls = np.concatenate(
            [self.geom_ids(f"walls{k}") for k in range(len(self.spec.buildings))]
        )
        self.wall_rgba = self.model.geom_rgba[self.walls].copy()

    def build_xml(self) -> str:
        return build_town_xml(self.spec)

    def build_props(self) -> list[PropSlot]:
        spec = self.spec
        right = -HALF - spec.right_paved
        left = HALF + spec.left_width
        slots = [
            PropSlot(
                self.prop(f"car{k}"),
                along=(6, 80),
                across=(right + 0.3, right + 1.1),
                p_show=0.5 if spec.right_paved > 1.5 else 0.15,
                colours=CAR_COLOURS,
                yaw_range=0.05,
            )
            for k in range(2)
        ]
        slots.append(
            PropSlot(
                self.prop("car2"),
                along=(12, 120),
                across=(HALF + 1.0, HALF + 2.4),
                p_show=0.5,
                colours=CAR_COLOURS,
                yaw_range=0.03,
            )
        )
        slots.append(
            PropSlot(
                self.prop("car3"),
                along=(18, 70),
                across=(-0.4, 0.4),
                p_show=0.25,
                colours=CAR_COLOURS,
                yaw_range=0.03,
            )
        )
        walk = [
            (right - 0.2 - spec.pavement, right - 0.4),
            (left + 0.4, left + 0.2 + spec.pavement),
        ]
        if spec.pavement == 0:
            walk = [(right - 3.0, right - 1.0), (left + 1.0, left + 3.0)]
        kerb = 0.15 if spec.kerb else 0.0  # props on the pavement stand on the kerb

        def on_pavement(name: str, p_show: float, **look: Any) -> list[PropSlot]:
            return [
                PropSlot(
                    self.prop(f"{name}{k}"),
                    along=(5, 60),
                    across=walk,
                    p_show=p_show,
                    z=kerb,
                    **look,
                )
                for k in range(2)
            ]

        slots += on_pavement("person", 0.5, colours=PEOPLE_COLOURS)
        slots += [
            PropSlot(self.prop(f"patch{k}"), along=(4, 60), across=(right, left), p_show=0.4)
            for k in range(2)
        ]
        slots += on_pavement("bin", 0.4)
        return slots

    def plan_surface(self, frames: Frames, u: np.ndarray) -> None:
        mats = self.road_mats[pick(len(self.road_mats), u[:, 0])]
        frames.write("geom_matid", self.road, mats[:, None].astype(np.int32))
        for k in self.road_mats:
            frames.write("mat_rgba", [k], self.tint((1, 1, 1), lerp(0.75, 1.25, u[:, 1])))
        paint = lerp(0.55, 1.0, u[:, 2])
        frames.write("geom_rgba", self.paint, self.tint((1, 1, 1), paint))
        frames.write("geom_rgba", self.yellow, self.tint((0.9, 0.72, 0.1), paint))
        verge = np.asarray(self.spec.verge) * lerp(0.7, 1.2, u[:, 3])[:, None]
        frames.write("mat_rgba", [self.m_verge], self.tint((1, 1, 1), verge))
        frames.write("mat_rgba", [self.m_pave], self.tint((1, 1, 1), lerp(0.75, 1.15, u[:, 4])))
        shade = lerp(0.75, 1.2, u[:, 5])[:, None, None]
        walls = np.clip(self.wall_rgba[None] * shade, 0, 1)
        walls[..., 3] = 1.0
        frames.write("geom_rgba", self.walls, walls)
