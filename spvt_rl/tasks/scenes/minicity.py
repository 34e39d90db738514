"""Mini-city world (F1Tenth stand-in): a printed road mat in a lab hall, seen from a 1:10 car.

A dark foam mat carries a printed two-lane road (2.4 m lanes, so the lane task's state ranges
apply; see `spvt_rl.tasks.minicity`), white edge lines, a yellow dashed centre line, printed cross
streets with stop bars every 8 m and toy buildings in bright colours on the blocks between them.
Around the mat: the lab floor, walls with doors and windows, ceiling light panels, tables.

omega varies the ceiling lights (direction, intensity, ambient; indoor haze is faint), mat and
floor tones, print contrast, toy colours, and shows toy cars, cones, toy trees, people's legs and
chairs.
"""

from __future__ import annotations

import numpy as np

from spvt_rl.tasks.render import CameraMount, Frames, Lighting
from spvt_rl.tasks.scenes.mjcf import Mjcf
from spvt_rl.tasks.scenes.path import PathScene, PropSlot, lerp, pick

LANE = 2.4
HALF = LANE / 2
BLOCK = 8.0  # cross street every BLOCK metres
WRAP = 6 * BLOCK
NEAR, FAR = -10.0, WRAP + 70.0
HALL = (-40.0, 260.0, -12.0, 12.0, 4.0)  # x0, x1, y0, y1, height of the lab hall
TOY_COLOURS = [
    (0.9, 0.15, 0.1), (0.1, 0.35, 0.85), (0.95, 0.8, 0.1), (0.1, 0.65, 0.25),
    (0.95, 0.95, 0.95), (0.95, 0.5, 0.1),
]  # fmt: skip
MAT_MATS = ("mat_foam", "mat_vinyl")


def build_minicity_xml() -> str:
    m = Mjcf.scene("minicity", "minicity", near=0.02, far=600.0, extent=100.0)
    x0, x1, y0, y1, height = HALL

    # hall: floor, walls, ceiling with light panels, tables and shelves along the walls
    m.batch("floor", material="floor").grid([x0, x1], [y0, y1], 0.0, tex_size=2.0)
    walls = m.batch("walls", (0.85, 0.82, 0.74, 1))
    walls.box((x0, y0 - 0.3, 0.0), (x1, y0, height))
    walls.box((x0, y1, 0.0), (x1, y1 + 0.3, height))
    walls.box((x1, y0, 0.0), (x1 + 0.3, y1, height))
    walls.box((x0 - 0.3, y0, 0.0), (x0, y1, height))
    m.batch("ceiling", (0.92, 0.92, 0.9, 1)).box((x0, y0, height), (x1, y1, height + 0.2))
    panels = m.batch("panels", (1.0, 1.0, 0.97, 1))
    doors = m.batch("doors", (0.45, 0.33, 0.22, 1))
    windows = m.batch("windows", (0.55, 0.65, 0.75, 1))
    furniture = m.batch("tables", (0.55, 0.5, 0.45, 1))
    rng = np.random.default_rng(7)
    for x in np.arange(NEAR, FAR + 40, 6.0):
        for y in (-6.0, 0.0, 6.0):
            panels.box((x, y - 0.6, height - 0.02), (x + 1.2, y + 0.6, height))
    for x in np.arange(NEAR, FAR + 40, 12.0):
        doors.box((x, y0, 0.0), (x + 1.0, y0 + 0.05, 2.1))
        windows.box((x + 5.0, y1 - 0.05, 1.0), (x + 8.0, y1, 2.6))
        for side, y in ((-1, y0 + 0.4), (1, y1 - 0.4)):
            if rng.random() < 0.7:
                yy = sorted((y, y - side * 0.8))
                furniture.box((x + 2.0, yy[0], 0.7), (x + 3.8, yy[1], 0.76))
                furniture.box((x + 2.05, yy[0], 0.0), (x + 2.15, yy[1], 0.7))
                furniture.box((x + 3.65, yy[0], 0.0), (x + 3.75, yy[1], 0.7))

    # the mat and the printed road
    road_y0, road_y1 = -HALF, HALF + LANE
    m.batch("mat", material="mat_foam").grid([NEAR - 5, FAR + 30], [-7.0, 9.0], 0.003, tex_size=1.0)
    asphalt = m.batch("print_road", (0.3, 0.3, 0.31, 1))
    asphalt.grid([NEAR - 5, FAR + 30], [road_y0, road_y1], 0.004)
    white = m.batch("print_white", (0.95, 0.95, 0.95, 1))
    yellow = m.batch("print_yellow", (0.95, 0.8, 0.15, 1))
    white.strip([NEAR - 5, FAR + 30], road_y0 + 0.04, road_y0 + 0.1, 0.005)
    white.strip([NEAR - 5, FAR + 30], road_y1 - 0.1, road_y1 - 0.04, 0.005)
    for x in np.arange(NEAR - 5, FAR + 30, 0.6):
        yellow.grid([x, x + 0.3], [HALF - 0.03, HALF + 0.03], 0.005)
    toys = [m.batch(f"toys{k}", (*c, 1)) for k, c in enumerate(TOY_COLOURS)]
    roofs = m.batch("toy_roofs", (0.5, 0.2, 0.15, 1))
    for x in np.arange(NEAR, FAR, BLOCK):
        for ya, yb in ((-7.0, road_y0), (road_y1, 9.0)):
            asphalt.grid([x, x + LANE], [ya, yb], 0.004)  # cross street
            white.grid([x - 0.1, x - 0.04], [ya, yb], 0.005)
            white.grid([x + LANE + 0.04, x + LANE + 0.1], [ya, yb], 0.005)
        white.grid([x + LANE + 0.15, x + LANE + 0.35], [road_y0, HALF], 0.005)  # stop bar
        # toy buildings on the blocks
        for ya, yb in ((-6.5, road_y0 - 0.5), (road_y1 + 0.5, 8.5)):
            bx = x + LANE + 0.6
            while bx < x + BLOCK - 1.0:
                w = rng.uniform(0.6, 1.4)
                dpt = rng.uniform(0.6, min(2.0, yb - ya))
                h = rng.uniform(0.3, 1.2)
                near_y = yb if ya < 0 else ya
                yy = sorted((near_y, near_y - dpt if ya < 0 else near_y + dpt))
                toys[int(rng.integers(len(toys)))].box((bx, yy[0], 0.0), (bx + w, yy[1], h))
                if rng.random() < 0.4:
                    roofs.roof(
                        (bx + w / 2, (yy[0] + yy[1]) / 2, h), w / 2, (yy[1] - yy[0]) / 2, 0.25
                    )
                bx += w + rng.uniform(0.1, 0.6)

    # distractors around the origin (see Prop)
    for k in range(3):
        car = m.batch(f"car{k}_body", (0.9, 0.15, 0.1, 1))
        car.box((-0.25, -0.13, 0.04), (0.25, 0.13, 0.14))
        car.box((-0.1, -0.1, 0.14), (0.12, 0.1, 0.2))
        m.batch(f"car{k}_wheels", (0.05, 0.05, 0.05, 1)).box((-0.2, -0.14, 0.0), (0.2, 0.14, 0.06))
    for k in range(3):
        m.batch(f"cone{k}_body", (1.0, 0.45, 0.05, 1)).cone((0, 0, 0), 0.05, 0.15, sides=6)
    for k in range(2):
        m.batch(f"tree{k}_trunk", (0.4, 0.28, 0.15, 1)).cylinder((0, 0, 0), 0.02, 0.25, sides=3)
        m.batch(f"tree{k}_crown", (0.15, 0.55, 0.2, 1)).ellipsoid(
            (0, 0, 0.35), (0.15, 0.15, 0.15), slices=5, stacks=2
        )
    for k in range(2):
        legs = m.batch(f"person{k}_legs", (0.2, 0.25, 0.45, 1))
        legs.box((-0.12, -0.2, 0.0), (0.12, -0.05, 0.85))
        legs.box((-0.12, 0.05, 0.0), (0.12, 0.2, 0.85))
        m.batch(f"person{k}_body", (0.6, 0.2, 0.2, 1)).box((-0.15, -0.25, 0.85), (0.15, 0.25, 1.5))
    chair = m.batch("chair0_frame", (0.2, 0.2, 0.22, 1))
    chair.box((-0.25, -0.25, 0.42), (0.25, 0.25, 0.47))
    chair.box((-0.25, -0.25, 0.47), (-0.2, 0.25, 0.95))
    chair.box((-0.03, -0.03, 0.0), (0.03, 0.03, 0.42))
    return m.xml()


class MiniCityScene(PathScene):
    """Wide-angle camera on a 0.5 m mast on the 1:10 car, looking down its lane (the 2.4 m
    lanes would leave the lines outside a lower, narrower view)."""

    camera = CameraMount(height=0.5, forward=0.1, tilt=0.3, fovy=(56.0, 60.0), jitter=(0.01, 0.02))
    # ceiling lights; indoors the haze is faint
    lighting = Lighting((0.9, 1.5), (0.3, 0.7), (0.3, 0.55), (150.0, 2000.0), (0.6, 0.9))
    wrap = WRAP

    def build_xml(self) -> str:
        return build_minicity_xml()

    def __init__(self) -> None:
        super().__init__()
        self.mat = self.geom_ids("mat")
        self.mat_mats = np.array([self.material_id(n) for n in MAT_MATS])
        self.m_floor = self.material_id("floor")
        self.road = self.geom_ids("print_road")
        self.white = self.geom_ids("print_white")
        self.yellow = self.geom_ids("print_yellow")
        self.toys = np.concatenate([self.geom_ids(f"toys{k}") for k in range(len(TOY_COLOURS))])
        self.toy_rgba = self.model.geom_rgba[self.toys].copy()

    def build_props(self) -> list[PropSlot]:
        beside = [(-6.0, -HALF - 0.3), (HALF + LANE + 0.3, 8.0)]
        off_mat = [(-11.0, -7.5), (9.5, 11.0)]
        slots = [
            PropSlot(
                self.prop(f"car{k}"),
                along=(1.0, 10.0),
                across=(HALF + 0.3, HALF + 2.1),
                p_show=0.4,
                colours=TOY_COLOURS,
                yaw_range=0.2,
            )
            for k in range(2)
        ]
        slots.append(
            PropSlot(
                self.prop("car2"),
                along=(2.0, 8.0),
                across=(-0.2, 0.2),
                p_show=0.2,
                colours=TOY_COLOURS,
                yaw_range=0.1,
            )
        )
        slots += [
            PropSlot(self.prop(f"cone{k}"), along=(0.8, 8.0), across=beside, p_show=0.5)
            for k in range(3)
        ]
        slots += [
            PropSlot(self.prop(f"tree{k}"), along=(1.0, 10.0), across=beside, p_show=0.5)
            for k in range(2)
        ]
        slots += [
            PropSlot(
                self.prop(f"person{k}"),
                along=(2.0, 15.0),
                across=off_mat,
                p_show=0.5,
                paint=(1,),
                colours=[(0.6, 0.2, 0.2), (0.2, 0.4, 0.6), (0.8, 0.8, 0.75)],
            )
            for k in range(2)
        ]
        slots.append(PropSlot(self.prop("chair0"), along=(2.0, 15.0), across=off_mat, p_show=0.5))
        return slots

    def plan_surface(self, frames: Frames, u: np.ndarray) -> None:
        mats = self.mat_mats[pick(len(self.mat_mats), u[:, 0])]
        frames.write("geom_matid", self.mat, mats[:, None].astype(np.int32))
        for k in self.mat_mats:
            frames.write("mat_rgba", [k], self.tint((1, 1, 1), lerp(0.7, 1.4, u[:, 1])))
        frames.write("mat_rgba", [self.m_floor], self.tint((1, 1, 1), lerp(0.8, 1.15, u[:, 2])))
        contrast = lerp(0.65, 1.0, u[:, 3])
        frames.write("geom_rgba", self.white, self.tint((0.95, 0.95, 0.95), contrast))
        frames.write("geom_rgba", self.yellow, self.tint((0.95, 0.8, 0.15), contrast))
        frames.write("geom_rgba", self.road, self.tint((0.3, 0.3, 0.31), lerp(0.75, 1.3, u[:, 4])))
        toys = np.clip(self.toy_rgba[None] * lerp(0.75, 1.15, u[:, 5])[:, None, None], 0, 1)
        toys[..., 3] = 1.0
        frames.write("geom_rgba", self.toys, toys)
