"""Taxi world (X-Plane stand-in): a 45 m runway with centreline, edge lines and touchdown-zone
bars, paved shoulders, grass, a parallel taxiway, hangars, a tower, tree lines and hills.

omega varies the runway surface (concrete / asphalt / weathered, brightness, rubber deposits
along the centreline), grass kind and colour, paint brightness, shoulder tone, and shows
distractors: skid marks and patches on the runway, aircraft on the taxiway, service vehicles,
cones and signs beside the runway.
"""

from __future__ import annotations

import numpy as np

from spvt_rl.tasks.render import CameraMount, Frames, Lighting
from spvt_rl.tasks.scenes.mjcf import Mjcf
from spvt_rl.tasks.scenes.path import PathScene, PropSlot, lerp, pick

HALF_WIDTH = 22.5  # runway half width [m]
STRIPE, GAP = 36.0, 24.0  # centreline dashes [m]
START, END = -400.0, 3600.0  # runway extent along x [m]

RUNWAY_MATS = ("runway_concrete", "runway_asphalt", "runway_weathered")
GRASS_MATS = ("grass_fine", "grass_dry", "grass_dark")
VEHICLE_COLOURS = [(0.9, 0.9, 0.85), (0.95, 0.75, 0.1), (0.8, 0.15, 0.1), (0.2, 0.3, 0.7)]
AIRCRAFT_COLOURS = [(0.95, 0.95, 0.95), (0.85, 0.85, 0.9), (0.6, 0.1, 0.1), (0.2, 0.25, 0.5)]


def build_runway_xml(wrap: float) -> str:
    m = Mjcf.scene("runway", "runway", near=0.1, far=6000.0, extent=1000.0)
    rng = np.random.default_rng(3)

    # ground, runway surface, shoulders, rubber band: textured quads (recoloured per frame)
    xs = [START, END]
    ground = m.batch("grass", material="grass_fine")
    ground.grid(
        [-3000.0, 6000.0],
        [-6000.0, -HALF_WIDTH - 7.5, HALF_WIDTH + 7.5, 6000.0],
        0.0,
        tex_size=20.0,
    )
    m.batch("runway", material="runway_concrete").strip(xs, -HALF_WIDTH, HALF_WIDTH, 0.02)
    m.batch("rubber", material="rubber").strip(xs, -5.0, 5.0, 0.021)
    shoulder = m.batch("shoulder", material="shoulder")
    for side in (-1, 1):
        shoulder.strip(xs, side * HALF_WIDTH, side * (HALF_WIDTH + 7.5), 0.012)

    # white paint: one merged mesh (edge lines, centreline dashes, touchdown-zone bars)
    paint = m.batch("paint", (1, 1, 1, 1))
    for side in (-1, 1):
        paint.strip(xs, side * (HALF_WIDTH - 1.4), side * (HALF_WIDTH - 0.5), 0.03)
    for x in np.arange(START, END, STRIPE + GAP):
        paint.grid([x, x + STRIPE], [-0.45, 0.45], 0.03)
    for k in range(5):
        for y in (-10.5, -7.5, -4.5, 4.5, 7.5, 10.5):
            paint.grid([150 * k, 150 * k + 22.5], [y - 0.9, y + 0.9], 0.03)

    # parallel taxiway and connectors, yellow centreline
    taxi = m.batch("taxiway", (0.3, 0.3, 0.31, 1))
    taxi.strip(xs, 108.0, 131.0, 0.015)
    for xc in np.arange(0.0, END, 600.0):
        taxi.grid([xc, xc + 23.0], [HALF_WIDTH + 7.5, 60.0, 108.0], 0.015)
    m.batch("yellow", (0.9, 0.75, 0.1, 1)).strip(xs, 119.3, 119.7, 0.02)

    lights = m.batch("edge_lights", (0.9, 0.9, 0.7, 1))
    for xl in np.arange(0.0, wrap + 400.0, 60.0):
        for side in (-1, 1):
            lights.cylinder((xl, side * (HALF_WIDTH + 1.5), 0.0), 0.12, 0.4, sides=5)

    # hangars (three paint schemes), roofs, terminal, tower
    walls = [
        m.batch(f"hangar{k}", c)
        for k, c in enumerate([(0.75, 0.75, 0.72, 1), (0.55, 0.6, 0.65, 1), (0.7, 0.62, 0.5, 1)])
    ]
    roofs = m.batch("roofs", (0.3, 0.32, 0.35, 1))
    for k, xh in enumerate(np.arange(-200.0, END, 230.0)):
        y0 = 170.0 + 40 * rng.random()
        walls[k % 3].box((xh, y0, 0.0), (xh + 55.0, y0 + 45.0, 14.0))
        roofs.roof((xh + 27.5, y0 + 22.5, 14.0), 27.5, 22.5, 5.0)
        if k % 3 == 0:
            walls[(k + 1) % 3].box((xh, -300.0, 0.0), (xh + 120.0, -260.0, 18.0))
    walls[0].cylinder((700.0, 240.0, 0.0), 4.0, 36.0)
    m.batch("glass", (0.2, 0.3, 0.35, 1)).box((694.0, 234.0, 36.0), (706.0, 246.0, 42.0))

    trees = m.batch("trees", (0.16, 0.3, 0.13, 1))
    for y in (-420.0, 430.0):
        for xt in np.arange(-600.0, END + 600.0, 110.0):
            trees.ellipsoid(
                (xt, y + 20 * rng.random(), 6.0),
                (60.0, 9.0, 9.0 + 4 * rng.random()),
                slices=6,
                stacks=3,
            )
    hills = m.batch("hills", (0.3, 0.37, 0.32, 1))
    for xh, yh, r, h in ((2500, -1500, 900, 90), (3500, 900, 1200, 140), (4200, -300, 800, 110)):
        hills.ellipsoid((xh, yh, -10.0), (r, r, h), slices=12, stacks=6)

    # distractors, each built around the origin (see Prop)
    for k, length in enumerate((14.0, 22.0, 9.0)):
        m.batch(f"skid{k}_mark", (0.07, 0.07, 0.07, 1)).box(
            (-length, -0.35, 0.031), (length, 0.35, 0.033)
        )
    for k in range(2):
        m.batch(f"patch{k}_tar", (0.15, 0.15, 0.16, 1)).cylinder((0, 0, 0.031), 3.0 + k, 0.002)
    for k in range(2):
        body = m.batch(f"plane{k}_body", (0.9, 0.9, 0.9, 1))
        body.cylinder((0, 0, 1.0), 1.3, 2.4, sides=6)  # squat fuselage section seen from afar
        body.box((-7.0, -1.1, 1.2), (7.0, 1.1, 3.2))
        body.box((-2.5, -9.0, 1.9), (1.0, 9.0, 2.2))
        body.box((-8.5, -0.15, 2.2), (-6.0, 0.15, 6.0))
        m.batch(f"plane{k}_gear", (0.1, 0.1, 0.1, 1)).box((-0.4, -0.4, 0.0), (0.4, 0.4, 1.2))
    for k in range(2):
        m.batch(f"truck{k}_body", (0.9, 0.9, 0.85, 1)).box((-3.5, -1.2, 0.5), (2.0, 1.2, 2.8))
        dark = m.batch(f"truck{k}_cab", (0.2, 0.2, 0.2, 1))
        dark.box((2.0, -1.2, 0.5), (3.8, 1.2, 2.3))
        dark.box((-3.5, -1.1, 0.0), (3.8, 1.1, 0.5))
    for k in range(2):
        m.batch(f"cone{k}_body", (1.0, 0.45, 0.05, 1)).cone((0, 0, 0), 0.25, 0.7)
    sign = m.batch("sign0_face", (0.95, 0.8, 0.1, 1))
    sign.box((-0.2, -1.5, 0.4), (0.2, 1.5, 1.4))
    m.batch("sign0_legs", (0.2, 0.2, 0.2, 1)).box((-0.1, -1.2, 0.0), (0.1, 1.2, 0.4))
    return m.xml()


class RunwayScene(PathScene):
    """Camera ~2.5 m above the runway on the aircraft, looking down the runway."""

    camera = CameraMount(height=2.5, forward=0.0, tilt=0.15, fovy=(36.0, 40.0), jitter=(0.1, 0.015))
    lighting = Lighting(visibility=(150.0, 3000.0))

    def build_xml(self) -> str:
        return build_runway_xml(self.wrap)

    def __init__(self) -> None:
        super().__init__()
        self.runway = self.geom_ids("runway")
        self.grass = self.geom_ids("grass")
        self.runway_mats = np.array([self.material_id(n) for n in RUNWAY_MATS])
        self.grass_mats = np.array([self.material_id(n) for n in GRASS_MATS])
        self.paint = self.geom_ids("paint")
        self.m_rubber = self.material_id("rubber")
        self.m_shoulder = self.material_id("shoulder")

    def build_props(self) -> list[PropSlot]:
        slots = [
            PropSlot(
                self.prop(f"skid{k}"),
                along=(5, 150),
                across=(-4.0, 4.0),
                p_show=0.5,
                yaw_range=0.04,
            )
            for k in range(3)
        ]
        slots += [
            PropSlot(self.prop(f"patch{k}"), along=(8, 200), across=(-18.0, 18.0), p_show=0.4)
            for k in range(2)
        ]
        slots += [
            PropSlot(
                self.prop(f"plane{k}"),
                along=(20, 400),
                across=[(40, 140), (-140, -40)],
                p_show=0.5,
                colours=AIRCRAFT_COLOURS,
            )
            for k in range(2)
        ]
        slots += [
            PropSlot(
                self.prop(f"truck{k}"),
                along=(10, 200),
                across=[(28, 70), (-70, -28)],
                p_show=0.4,
                colours=VEHICLE_COLOURS,
            )
            for k in range(2)
        ]
        slots += [
            PropSlot(
                self.prop(f"cone{k}"), along=(5, 80), across=[(24, 34), (-34, -24)], p_show=0.4
            )
            for k in range(2)
        ]
        slots.append(
            PropSlot(
                self.prop("sign0"),
                along=(10, 200),
                across=[(32, 40), (-40, -32)],
                p_show=0.5,
                yaw_range=0.3,
            )
        )
        return slots

    def plan_surface(self, frames: Frames, u: np.ndarray) -> None:
        mats = self.runway_mats[pick(len(self.runway_mats), u[:, 0])]
        frames.write("geom_matid", self.runway, mats[:, None].astype(np.int32))
        grass = self.grass_mats[pick(len(self.grass_mats), u[:, 3])]
        frames.write("geom_matid", self.grass, grass[:, None].astype(np.int32))
        # one tint per material slot (the chosen one is the one that shows)
        for k in self.runway_mats:
            frames.write("mat_rgba", [k], self.tint((1, 1, 1), lerp(0.7, 1.1, u[:, 1])))
        green = np.stack(
            [lerp(0.7, 1.1, u[:, 4]), lerp(0.8, 1.1, u[:, 4]), lerp(0.7, 1.0, u[:, 4])], 1
        )
        for k in self.grass_mats:
            frames.write("mat_rgba", [k], self.tint((1, 1, 1), green))
        rubber = np.concatenate([np.full((len(u), 3), 0.05), lerp(0.0, 0.5, u[:, 2:3])], 1)
        frames.write("mat_rgba", [self.m_rubber], rubber[:, None, :])
        frames.write("geom_rgba", self.paint, self.tint((1, 1, 1), lerp(0.6, 1.0, u[:, 5])))
        frames.write("mat_rgba", [self.m_shoulder], self.tint((1, 1, 1), lerp(0.6, 1.3, u[:, 6])))
