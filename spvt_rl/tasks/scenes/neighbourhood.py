"""Drone world (AirSim "neighbourhood" stand-in): lawns, a street, houses with gable roofs, trees,
fences and hedges, and the obstacle: a brick-red box (a garden shed / wall) in front of the hover
point, at the axis-aligned box `OBSTACLE` (world coordinates, metres) that the drone task uses for
its collision check.

The camera is fixed to the drone body looking along its +x axis, tilted down by a few degrees;
the state (x, y, z, roll, pitch, yaw, ...) places it. omega varies the sun, sky and haze, lawn,
street and house tones, and shows parked cars, bins, garden furniture, bushes and people outside
the flight corridor (|y| < 5 m in front of the obstacle), so that the obstacle is the only thing
in the drone's way.

omega keys: sun [n, 3], ambient, sky [n, 3], visibility, jitter [n, 6], fov, surface [n, 8],
props [n, P, 4] (as the path worlds, without `progress`).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from spvt_rl.tasks.render import (
    HIDDEN_GROUP,
    CameraMount,
    Frames,
    Lighting,
    Scene,
    euler_matrices,
    look_frames,
    uniform,
)
from spvt_rl.tasks.scenes.mjcf import Mjcf
from spvt_rl.tasks.scenes.path import N_SURFACE, lerp, paint_palette, pick, sample_view

OBSTACLE = ((8.0, -2.5, 0.0), (10.0, 2.5, 6.0))  # (lower corner, upper corner) [m]
HOUSE_COLOURS = [(0.9, 0.88, 0.8), (0.75, 0.6, 0.45), (0.6, 0.68, 0.75), (0.85, 0.75, 0.55)]
CAR_COLOURS = [(0.8, 0.1, 0.1), (0.1, 0.2, 0.6), (0.9, 0.9, 0.9), (0.1, 0.1, 0.1), (0.6, 0.6, 0.6)]
GRASS_MATS = ("lawn", "lawn_dry")


def build_neighbourhood_xml(obstacle=OBSTACLE) -> str:
    m = Mjcf.scene("neighbourhood", "neighbourhood", near=0.05, far=2000.0, extent=200.0)
    rng = np.random.default_rng(11)

    m.batch("grass", material="lawn").grid(
        [-600.0, 800.0], [-600.0, -16.0, -6.0, 600.0], 0.0, tex_size=5.0
    )
    m.batch("street", material="street").grid([-600.0, 800.0], [-16.0, -10.0], 0.01, tex_size=8.0)
    m.batch("grass", material="lawn").grid([-600.0, 800.0], [-10.0, -6.0], 0.0, tex_size=5.0)
    paint = m.batch("street_paint", (0.9, 0.85, 0.6, 1))
    for x in np.arange(-100.0, 200.0, 6.0):
        paint.grid([x, x + 3.0], [-13.1, -12.9], 0.015)
    m.batch("walk", (0.7, 0.7, 0.68, 1)).grid([-600.0, 800.0], [-10.0, -8.5], 0.02)

    # the obstacle: a brick box exactly at OBSTACLE, with a darker door
    lo, hi = obstacle
    obstacle = m.batch("obstacle", material="bricks")
    centre = tuple((a + b) / 2 for a, b in zip(lo, hi))
    obstacle.grid([lo[0], hi[0]], [lo[1], hi[1]], hi[2], tex_size=1.0)  # roof
    for loop in (
        [
            (lo[0], lo[1], lo[2]),
            (lo[0], hi[1], lo[2]),
            (lo[0], hi[1], hi[2]),
            (lo[0], lo[1], hi[2]),
        ],
        [
            (hi[0], lo[1], lo[2]),
            (hi[0], lo[1], hi[2]),
            (hi[0], hi[1], hi[2]),
            (hi[0], hi[1], lo[2]),
        ],
        [
            (lo[0], lo[1], lo[2]),
            (lo[0], lo[1], hi[2]),
            (hi[0], lo[1], hi[2]),
            (hi[0], lo[1], lo[2]),
        ],
        [
            (lo[0], hi[1], lo[2]),
            (hi[0], hi[1], lo[2]),
            (hi[0], hi[1], hi[2]),
            (lo[0], hi[1], hi[2]),
        ],
    ):
        obstacle.textured_polygon(loop, centre, tex_size=1.0)
    m.batch("obstacle_door", (0.25, 0.2, 0.18, 1)).box((lo[0] - 0.02, -0.6, 0.0), (lo[0], 0.6, 2.2))

    # houses in rows on both sides and behind, gable roofs
    walls = [m.batch(f"house{k}", (*c, 1)) for k, c in enumerate(HOUSE_COLOURS)]
    roofs = m.batch("roofs", (0.35, 0.2, 0.18, 1))
    windows = m.batch("windows", (0.25, 0.3, 0.38, 1))
    for y_row, facing in ((-26.0, 1), (14.0, -1), (34.0, -1)):
        x = -40.0 + 10 * rng.random()
        while x < 120.0:
            w, dpt, h = rng.uniform(9, 14), rng.uniform(8, 11), rng.uniform(3.5, 6.5)
            y0, y1 = (y_row, y_row + dpt) if facing < 0 else (y_row - dpt, y_row)
            walls[int(rng.integers(len(walls)))].box((x, y0, 0.0), (x + w, y1, h))
            roofs.roof((x + w / 2, (y0 + y1) / 2, h), w / 2 + 0.3, (y1 - y0) / 2 + 0.3, 2.5)
            y_face = y0 - 0.02 if facing < 0 else y1 + 0.02
            for wx in (x + 1.5, x + w - 3.0):
                yy = sorted((y_face, y_face + (0.02 if facing < 0 else -0.02)))
                windows.box((wx, yy[0], 1.2), (wx + 1.5, yy[1], 2.4))
            x += w + rng.uniform(6, 14)
    # trees and hedges outside the flight corridor
    trunks = m.batch("trunks", (0.35, 0.25, 0.15, 1))
    crowns = m.batch("crowns", (0.18, 0.36, 0.14, 1))
    for _ in range(45):
        x, y = rng.uniform(-40, 110), rng.uniform(-40, 45)
        if (abs(y) < 6.0 and -10 < x < 40) or -17 < y < -5:
            continue
        h, r = rng.uniform(2.0, 4.0), rng.uniform(1.5, 3.5)
        trunks.cylinder((x, y, 0.0), 0.2, h, sides=4)
        crowns.ellipsoid((x, y, h + 0.7 * r), (r, r, r), slices=6, stacks=3)
    hedge = m.batch("hedges", (0.2, 0.35, 0.16, 1))
    fence = m.batch("fences", (0.85, 0.85, 0.82, 1))
    for x0 in np.arange(-40.0, 120.0, 25.0):
        hedge.box((x0, 7.0, 0.0), (x0 + 18.0, 7.8, 1.2))
        fence.box((x0, -7.0, 0.0), (x0 + 20.0, -6.9, 1.0))
    # distant treeline
    far = m.batch("treeline", (0.2, 0.3, 0.2, 1))
    for x in np.arange(-200.0, 400.0, 60.0):
        far.ellipsoid((x, 120.0 + 30 * rng.random(), 0.0), (40.0, 15.0, 14.0), slices=6, stacks=3)
        far.ellipsoid((x, -140.0 - 30 * rng.random(), 0.0), (40.0, 15.0, 14.0), slices=6, stacks=3)
    far.ellipsoid((250.0, 0.0, 0.0), (30.0, 60.0, 18.0), slices=6, stacks=3)

    # distractors around the origin (see Prop)
    for k in range(3):
        body = m.batch(f"car{k}_body", (0.8, 0.1, 0.1, 1))
        body.box((-2.2, -0.9, 0.3), (2.2, 0.9, 1.0))
        body.box((-1.1, -0.8, 1.0), (1.0, 0.8, 1.5))
        m.batch(f"car{k}_dark", (0.05, 0.05, 0.06, 1)).box((-1.8, -0.92, 0.0), (1.8, 0.92, 0.35))
    for k in range(2):
        m.batch(f"bin{k}_body", (0.2, 0.3, 0.2, 1)).box((-0.3, -0.3, 0.0), (0.3, 0.3, 1.1))
    for k in range(2):
        m.batch(f"bush{k}_body", (0.22, 0.42, 0.16, 1)).ellipsoid(
            (0, 0, 0.5), (1.0, 1.0, 0.7), slices=6, stacks=3
        )
    for k in range(2):
        m.batch(f"person{k}_body", (0.3, 0.3, 0.5, 1)).box((-0.2, -0.25, 0.0), (0.2, 0.25, 1.75))
    table = m.batch("table0_top", (0.9, 0.9, 0.9, 1))
    table.box((-0.6, -0.6, 0.7), (0.6, 0.6, 0.75))
    table.cylinder((0, 0, 0), 0.05, 0.7, sides=4)
    table.cylinder((0, 0, 0.75), 0.04, 1.2, sides=4)
    table.cone((0, 0, 1.9), 1.3, 0.5, sides=6)
    return m.xml()


class PropArea:
    """Where a drone-world distractor may stand: x and y ranges (world metres)."""

    def __init__(self, prop, x: tuple[float, float], ys: list[tuple[float, float]], p_show: float,
                 paint: tuple[int, ...] | None = None, colours=None) -> None:  # fmt: skip
        self.prop = prop
        self.x = x
        self.ys = np.array(ys, dtype=float)
        self.p_show = p_show
        self.paint, self.colours = paint_palette(prop, paint, colours)

    def plan(self, frames: Frames, u: np.ndarray) -> None:
        b = len(u)
        band = pick(len(self.ys), u[:, 2])
        frac = u[:, 2] * len(self.ys) - band
        anchor = np.stack(
            [lerp(*self.x, u[:, 1]), lerp(self.ys[band, 0], self.ys[band, 1], frac), np.zeros(b)],
            axis=1,
        )
        pos, mat = self.prop.poses(anchor, (2.0 * u[:, 3] - 1.0) * math.pi)
        ids = self.prop.ids
        frames.write("geom_xpos", ids, pos)
        frames.write("geom_xmat", ids, mat)
        group = np.where(u[:, 0] < self.p_show, 0, HIDDEN_GROUP).astype(np.int32)
        frames.write("geom_group", ids, group[:, None])
        if len(self.paint):
            colour = self.colours[pick(len(self.colours), (u[:, 3] * 7.31) % 1.0)]
            rgba = np.concatenate([colour, np.ones((b, 1))], axis=1)[:, None, :]
            frames.write("geom_rgba", self.paint, rgba)


class NeighbourhoodScene(Scene):
    """Forward drone camera; states are the quadrotor's [x, y, z, roll, pitch, yaw, ...]."""

    # tilt relative to the body; the height is the drone's own (its state)
    camera = CameraMount(height=0.0, forward=0.1, tilt=0.12, fovy=(68.0, 72.0), jitter=(0.02, 0.01))
    lighting = Lighting(sun_elevation=(0.1, 1.3), visibility=(60.0, 800.0))
    n_props = 12

    def build_xml(self) -> str:
        return build_neighbourhood_xml(self.obstacle)

    def __init__(self, obstacle=OBSTACLE) -> None:
        self.obstacle = tuple(tuple(float(v) for v in corner) for corner in obstacle)
        super().__init__()
        self.grass = self.geom_ids("grass")
        self.grass_mats = np.array([self.material_id(n) for n in GRASS_MATS])
        self.m_street = self.material_id("street")
        self.m_bricks = self.material_id("bricks")
        self.houses = np.concatenate(
            [self.geom_ids(f"house{k}") for k in range(len(HOUSE_COLOURS))]
        )
        self.house_rgba = self.model.geom_rgba[self.houses].copy()
        side = [(-40.0, -17.0), (8.0, 12.0)]
        street = [(-15.5, -14.5), (-11.5, -10.5)]
        self.areas = [
            PropArea(self.prop(f"car{k}"), (-20.0, 60.0), street, 0.6, colours=CAR_COLOURS)
            for k in range(3)
        ]
        self.areas += [PropArea(self.prop(f"bin{k}"), (-10.0, 40.0), [(-9.5, -9.0), (7.9, 8.5)],
                                0.5) for k in range(2)]  # fmt: skip
        self.areas += [PropArea(self.prop(f"bush{k}"), (-10.0, 50.0), side, 0.5) for k in range(2)]
        self.areas += [
            PropArea(
                self.prop(f"person{k}"),
                (-5.0, 40.0),
                [(-9.8, -8.7), (8.0, 12.0)],
                0.5,
                (0,),
                [(0.2, 0.2, 0.5), (0.6, 0.2, 0.2), (0.8, 0.7, 0.5)],
            )
            for k in range(2)
        ]
        self.areas.append(PropArea(self.prop("table0"), (0.0, 40.0), [(9.0, 12.0)], 0.5))

    def sample_omega(self, n: int, generator: torch.Generator) -> dict[str, Tensor]:
        g = generator
        look, jitter = sample_view(self, n, g)
        return {
            **look,
            "jitter": jitter,
            "fov": uniform(n, *self.camera.fovy, g),
            "surface": torch.rand(n, N_SURFACE, generator=g),
            "props": torch.rand(n, self.n_props, 4, generator=g),
        }

    def plan(self, states: np.ndarray, omega: dict[str, np.ndarray]) -> Frames:
        jit = omega["jitter"].astype(np.float64)
        body = euler_matrices(states[:, 3], states[:, 4], states[:, 5])
        mount = euler_matrices(jit[:, 3], self.camera.tilt + jit[:, 4], jit[:, 5])
        rot = body @ mount
        offset = np.array([self.camera.forward, 0.0, 0.0])
        pos = states[:, 0:3] + body @ offset + jit[:, 0:3]
        frames = look_frames(omega, pos, rot)
        u = omega["surface"].astype(np.float64)
        grass = self.grass_mats[pick(len(self.grass_mats), u[:, 0])]
        frames.write("geom_matid", self.grass, grass[:, None].astype(np.int32))
        for k in self.grass_mats:
            frames.write("mat_rgba", [k], _tint(lerp(0.75, 1.2, u[:, 1])))
        frames.write("mat_rgba", [self.m_street], _tint(lerp(0.75, 1.25, u[:, 2])))
        frames.write("mat_rgba", [self.m_bricks], _tint(lerp(0.8, 1.15, u[:, 3])))
        houses = np.clip(self.house_rgba[None] * lerp(0.75, 1.15, u[:, 4])[:, None, None], 0, 1)
        houses[..., 3] = 1.0
        frames.write("geom_rgba", self.houses, houses)
        props = omega["props"].astype(np.float64)
        for k, area in enumerate(self.areas):
            area.plan(frames, props[:, k])
        return frames


def _tint(scale: np.ndarray) -> np.ndarray:
    """RGBA [B, 1, 4]: white scaled by `scale` [B], alpha 1."""
    rgb = np.repeat(np.asarray(scale, dtype=float)[:, None], 3, axis=1)
    return np.concatenate([rgb, np.ones((len(rgb), 1))], axis=1)[:, None, :]
