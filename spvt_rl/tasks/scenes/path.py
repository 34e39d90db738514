"""Shared machinery of the three path-following worlds (runway, road towns, mini city).

Every path world is a long straight strip along the world +x axis whose followed lane has its
centre on the line y = 0. A state (d, psi, ...) puts the vehicle's camera at lateral offset
y = d (d > 0: left of the centreline) with heading psi (psi > 0: turned left, towards +y), the
convention of the bicycle model (d' = d + v sin(psi) dt). How far along the strip the vehicle is
(`progress` [m]) is not part of the state: it belongs to omega, like the weather.

omega keys (all [n] unless noted), drawn by `PathScene.sample_omega`:
  progress        metres along the strip (wraps every `wrap` metres)
  sun             [n, 3] azimuth [rad], elevation [rad], intensity
  ambient         ambient light level
  sky             [n, 3] sky / haze colour (RGB in [0, 1])
  visibility      metres at which the haze is complete
  jitter          [n, 6] camera-mount offsets dx, dy, dz [m] and droll, dpitch, dyaw [rad]
  fov             vertical field of view [deg]
  surface         [n, 8] uniform draws each world maps to its materials and colours
  props           [n, P, 4] uniform draws per distractor slot: shown?, along, across, look
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from spvt_rl.tasks.render import (
    HIDDEN_GROUP,
    CameraMount,
    Frames,
    Lighting,
    Prop,
    Scene,
    euler_matrices,
    look_frames,
    sample_look,
    uniform,
)

N_SURFACE = 8


def lerp(lo, hi, u):
    """lo + (hi - lo) u (numbers or arrays)."""
    return lo + (np.asarray(hi) - np.asarray(lo)) * u


def pick(n_options: int, u: np.ndarray) -> np.ndarray:
    """Index in range(n_options) chosen by uniform draws u in [0, 1)."""
    return np.minimum((np.asarray(u) * n_options).astype(np.int64), n_options - 1)


def sample_view(scene: Any, n: int, generator: torch.Generator) -> tuple[dict[str, Tensor], Tensor]:
    """What every scene draws first for omega, in this order: the look (`sample_look` with the
    scene's `lighting`) and the camera jitter [n, 6] (position, then rotation, within +- the two
    values of `camera.jitter`). `scene`: a `Scene` with those attributes."""
    look = sample_look(n, generator, scene.lighting)
    pos, rot = scene.camera.jitter
    jitter = torch.cat(
        [uniform(n, -pos, pos, generator, 3), uniform(n, -rot, rot, generator, 3)],
        dim=1,
    )
    return look, jitter


def paint_palette(
    prop: Prop, paint: tuple[int, ...] | None, colours: list[tuple[float, float, float]] | None
) -> tuple[np.ndarray, np.ndarray]:
    """The geom ids a distractor recolours per frame and its palette [n, 3]. `paint` indexes
    the prop's geoms; None: its body (geom 0) where a palette is given, else nothing."""
    if paint is None:
        paint = (0,) if colours else ()
    ids = prop.ids[list(paint)] if paint else np.zeros(0, dtype=np.int64)
    return ids, np.array(colours or [(1.0, 1.0, 1.0)], dtype=float)


class PropSlot:
    """A distractor slot: a `Prop` plus where it may appear relative to the camera.

    `along`: range of distances ahead of the camera [m]; `across`: one or several bands of world
    y [m] (one is chosen per frame); `p_show`: probability the slot is shown; `colours`: palette
    for the parts listed in `paint` (indices into the prop's geoms; default: its body when a
    palette is given); `z`: height of the prop's origin; `yaw_range`: +- yaw [rad].
    """

    def __init__(
        self,
        prop: Prop,
        *,
        along: tuple[float, float],
        across: tuple[float, float] | list[tuple[float, float]],
        p_show: float = 0.5,
        paint: tuple[int, ...] | None = None,
        colours: list[tuple[float, float, float]] | None = None,
        z: float = 0.0,
        yaw_range: float = math.pi,
    ) -> None:
        self.prop = prop
        self.along = along
        self.across = np.array(across if isinstance(across, list) else [across], dtype=float)
        self.p_show = p_show
        self.paint, self.colours = paint_palette(prop, paint, colours)
        self.z = z
        self.yaw_range = yaw_range

    def plan(self, frames: Frames, u: np.ndarray, cam_x: np.ndarray) -> None:
        """Add this slot's writes for draws u [B, 4] and camera x [B]."""
        b = len(cam_x)
        shown = u[:, 0] < self.p_show
        x = cam_x + lerp(*self.along, u[:, 1])
        band = pick(len(self.across), u[:, 2])
        frac = u[:, 2] * len(self.across) - band
        y = lerp(self.across[band, 0], self.across[band, 1], frac)
        yaw = (2.0 * u[:, 3] - 1.0) * self.yaw_range
        anchor = np.stack([x, y, np.full(b, self.z)], axis=1)
        pos, mat = self.prop.poses(anchor, yaw)
        ids = self.prop.ids
        frames.write("geom_xpos", ids, pos)
        frames.write("geom_xmat", ids, mat)
        group = np.where(shown, 0, HIDDEN_GROUP)[:, None].repeat(len(ids), 1)
        frames.write("geom_group", ids, group.astype(np.int32))
        if len(self.paint):
            colour = self.colours[pick(len(self.colours), (u[:, 3] * 7.31) % 1.0)]
            rgba = np.concatenate([colour, np.ones((b, 1))], axis=1)
            frames.write("geom_rgba", self.paint, rgba[:, None, :].repeat(len(self.paint), 1))


class PathScene(Scene):
    """A straight-strip world; subclasses build the MJCF and the props and map `surface`."""

    # the camera on the vehicle and the look's ranges (overridden per world)
    camera = CameraMount(height=1.4, forward=0.0, tilt=0.1, fovy=(40.0, 44.0), jitter=(0.05, 0.015))
    lighting = Lighting()
    wrap = 600.0  # progress wraps every `wrap` metres (the world extends past it)
    n_props = 12

    def __init__(self) -> None:
        super().__init__()
        self.slots: list[PropSlot] = self.build_props()
        if len(self.slots) > self.n_props:
            raise ValueError(f"{type(self).__name__}: {len(self.slots)} props > {self.n_props}")

    def build_props(self) -> list[PropSlot]:
        return []

    # ---- omega ---------------------------------------------------------------------------------
    def sample_omega(self, n: int, generator: torch.Generator) -> dict[str, Tensor]:
        g = generator
        look, jitter = sample_view(self, n, g)
        return {
            "progress": uniform(n, 0.0, self.wrap, g),
            **look,
            "jitter": jitter,
            "fov": uniform(n, *self.camera.fovy, g),
            "surface": torch.rand(n, N_SURFACE, generator=g),
            "props": torch.rand(n, self.n_props, 4, generator=g),
        }

    # ---- a batch of frames -----------------------------------------------------------------------
    def plan(self, states: np.ndarray, omega: dict[str, np.ndarray]) -> Frames:
        d, psi = states[:, 0], states[:, 1]
        x = np.mod(omega["progress"].astype(np.float64), self.wrap)
        jit = omega["jitter"].astype(np.float64)
        fwd = self.camera.forward
        pos = np.stack(
            [
                x + fwd * np.cos(psi) + jit[:, 0],
                d + fwd * np.sin(psi) + jit[:, 1],
                self.camera.height + jit[:, 2],
            ],
            axis=1,
        )
        rot = euler_matrices(jit[:, 3], self.camera.tilt + jit[:, 4], psi + jit[:, 5])
        frames = look_frames(omega, pos, rot)
        self.plan_surface(frames, omega["surface"].astype(np.float64))
        props = omega["props"].astype(np.float64)
        for k, slot in enumerate(self.slots):
            slot.plan(frames, props[:, k], x)
        return frames

    def plan_surface(self, frames: Frames, u: np.ndarray) -> None:
        """Map the `surface` draws [B, 8] onto materials and colours (per world)."""

    # helpers for plan_surface
    @staticmethod
    def tint(base: np.ndarray | tuple, scale: np.ndarray) -> np.ndarray:
        """RGBA [B, 1, 4]: `base` RGB scaled per frame by `scale` [B] or [B, 3], alpha 1."""
        base = np.asarray(base, dtype=float)[:3]
        scale = np.asarray(scale, dtype=float)
        rgb = base * (scale[:, None] if scale.ndim == 1 else scale)
        return np.concatenate([rgb, np.ones((len(rgb), 1))], axis=1)[:, None, :]
