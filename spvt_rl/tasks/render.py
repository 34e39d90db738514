"""The true cameras h(s, omega): MuJoCo scenes rendered offscreen, grayscale, area-downsampled.

A `Scene` is one MJCF world (`spvt_rl.tasks.scenes`) that knows how a state places its camera
and how a perceptual environment omega dresses it (sun, ambient light, sky and haze, surface
materials and colours, distractor objects, camera-mount jitter). A `Camera` owns one or more
scenes (the lane task has four towns), renders batches of states with one omega per image,
converts to grayscale, averages `factor x factor` pixel blocks down to the task's image size,
adds sensor noise and scales to [-1, 1].

omega is a `TensorDict` with batch size [n]; `Camera.sample_omega` draws it from a
`torch.Generator`, so images are reproducible from (states, omega). The sensor-noise draw is part
of omega too (`noise_std`, `noise_seed`), which makes `render(states, omega=omega)` a pure
function of its inputs.

Speed (Mesa's software rasteriser, 2 cores): shadows and multisampling are off (each costs 2-40x
per frame); a scene turns a whole batch into per-frame arrays at once (`Scene.plan`, numpy), so
the per-frame Python work is a handful of array writes; several frames are drawn side by side
and read back together; static scenery is merged into few meshes (`scenes.mjcf`). Haze is added
after rendering from the depth buffer (exact per pixel, where OpenGL's per-vertex fog would need
finely cut geometry).
"""

from __future__ import annotations

import math
import os
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import torch
from tensordict import TensorDict
from torch import Tensor


def _use_egl_if_mujoco_chose_before_us() -> None:
    """Headless EGL even when mujoco was imported before spvt_rl could set MUJOCO_GL.

    torchrl imports mujoco at its own import; with MUJOCO_GL unset at that moment mujoco picks
    GLFW, which needs a display. When MUJOCO_GL was unset then and is "egl" now (spvt_rl's
    default), switch mujoco's renderer to its EGL context; an explicit user choice is kept.
    """
    from mujoco.rendering.classic import gl_context

    chosen_at_import = getattr(gl_context, "_MUJOCO_GL", None)
    if chosen_at_import != "" or os.environ.get("MUJOCO_GL", "").lower() != "egl":
        return
    if os.environ.get("PYOPENGL_PLATFORM", "egl") != "egl":
        return
    try:
        from mujoco.egl import GLContext
    except (ImportError, OSError):  # no EGL here: keep mujoco's own choice
        return
    gl_context.GLContext = GLContext


_use_egl_if_mujoco_chose_before_us()

GRAY_WEIGHTS = (0.299, 0.587, 0.114)  # ITU-R BT.601 luma
_GRAY = np.array(GRAY_WEIGHTS, dtype=np.float32)
HIDDEN_GROUP = 5  # geom group the scenes never draw (hidden distractors cost nothing)


# ---- small geometry helpers ---------------------------------------------------------------------
def euler_matrices(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Body-to-world rotations R = Rz(yaw) Ry(pitch) Rx(roll), [B, 3, 3] (z up, pitch > 0 is
    nose down), the convention of `spvt_rl.dynamics.rotation`."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    rows = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def yaw_matrices(yaw: np.ndarray) -> np.ndarray:
    """Rotations about world z, [..., 3, 3]."""
    c, s = np.cos(yaw), np.sin(yaw)
    z, o = np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack(
        [np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2
    )


# MuJoCo cameras look along their -z axis with +x right and +y up. A body looks along +x with
# +z up, so the camera axes in body coordinates are: right = -y_b, up = z_b, back = -x_b.
_BODY_TO_CAMERA = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def camera_matrices(body_rotation: np.ndarray) -> np.ndarray:
    """MuJoCo `cam_xmat` rows [B, 9] for cameras looking along their body's +x axis."""
    return (body_rotation @ _BODY_TO_CAMERA).reshape(-1, 9)


def uniform(n: int, lo: float, hi: float, generator: torch.Generator, *shape: int) -> Tensor:
    """U(lo, hi) draws [n, *shape] from `generator` (float32)."""
    return lo + (hi - lo) * torch.rand(n, *shape, generator=generator)


def log_uniform(n: int, lo: float, hi: float, generator: torch.Generator) -> Tensor:
    return torch.exp(uniform(n, math.log(lo), math.log(hi), generator))


def sun_light(
    azimuth: np.ndarray, elevation: np.ndarray, intensity: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Direction [B, 3] and colour [B, 3] of a directional sun; low suns are dimmer and warmer."""
    ce = np.cos(elevation)
    towards = np.stack([ce * np.cos(azimuth), ce * np.sin(azimuth), np.sin(elevation)], -1)
    warmth = np.clip(1.0 - elevation / 0.45, 0.0, 1.0)
    colour = np.stack([np.ones_like(warmth), 1.0 - 0.25 * warmth, 1.0 - 0.5 * warmth], -1)
    return -towards, colour * intensity[:, None]


@dataclass(frozen=True)
class Lighting:
    """The ranges a scene draws its look from: sun elevation [rad], sun intensity, ambient
    light, haze visibility [m] (log-uniform) and sky brightness."""

    sun_elevation: tuple[float, float] = (0.08, 1.3)
    sun_intensity: tuple[float, float] = (0.35, 0.9)
    ambient: tuple[float, float] = (0.2, 0.5)
    visibility: tuple[float, float] = (80.0, 2500.0)
    sky_brightness: tuple[float, float] = (0.45, 0.95)


@dataclass(frozen=True)
class CameraMount:
    """Where the camera sits on the vehicle: height and offset ahead of the reference point
    [m], downward tilt [rad], range of the vertical field of view [deg], and the mount's
    jitter per frame (position +- [m], rotation +- [rad])."""

    height: float
    forward: float
    tilt: float
    fovy: tuple[float, float]
    jitter: tuple[float, float]


def sample_look(n: int, generator: torch.Generator, lighting: Lighting) -> dict[str, Tensor]:
    """The time-of-day part of omega: sun [n, 3] (azimuth, elevation, intensity), ambient [n],
    sky / haze colour [n, 3] (grey to blue) and visibility [n] (log-uniform, metres)."""
    g = generator
    sun = torch.stack(
        [
            uniform(n, 0.0, 2 * math.pi, g),
            uniform(n, *lighting.sun_elevation, g),
            uniform(n, *lighting.sun_intensity, g),
        ],
        dim=1,
    )
    brightness = uniform(n, *lighting.sky_brightness, g)
    blueness = uniform(n, 0.0, 1.0, g)
    sky = torch.stack(
        [1.0 - 0.35 * blueness, 1.0 - 0.15 * blueness, torch.ones(n)], dim=1
    ) * brightness.unsqueeze(1)
    return {
        "sun": sun,
        "ambient": uniform(n, *lighting.ambient, g),
        "sky": sky,
        "visibility": log_uniform(n, *lighting.visibility, g),
    }


def look_frames(omega: dict[str, np.ndarray], pos: np.ndarray, rot: np.ndarray) -> Frames:
    """`Frames` for camera positions [B, 3], body rotations [B, 3, 3] and omega's look keys."""
    sun = omega["sun"].astype(np.float64)
    light_dir, light_colour = sun_light(sun[:, 0], sun[:, 1], sun[:, 2])
    return Frames(
        cam_pos=pos,
        cam_mat=camera_matrices(rot),
        fovy=omega["fov"].astype(np.float64),
        light_dir=light_dir,
        light_diffuse=light_colour,
        ambient=omega["ambient"].astype(np.float64),
        haze=omega["sky"].astype(np.float64),
        visibility=omega["visibility"].astype(np.float64),
    )


# ---- per-batch plans ----------------------------------------------------------------------------
@dataclass
class Frames:
    """Everything that changes between frames, for a batch of B frames (numpy, batch first).

    `writes` lists extra (target, ids, values) triples: `target` names an array of
    `model` or `data` (e.g. "geom_rgba", "geom_xpos"), `values` is [B, len(ids), ...].
    """

    cam_pos: np.ndarray  # [B, 3]
    cam_mat: np.ndarray  # [B, 9]
    fovy: np.ndarray  # [B] degrees
    light_dir: np.ndarray  # [B, 3]
    light_diffuse: np.ndarray  # [B, 3]
    ambient: np.ndarray  # [B]
    haze: np.ndarray  # [B, 3] sky / haze colour in [0, 1]
    visibility: np.ndarray  # [B] metres at which the haze is complete
    writes: list[tuple[str, np.ndarray, np.ndarray]] = field(default_factory=list)
    resolved: list = field(default_factory=list, repr=False)  # (array, ids, values), internal

    def write(self, target: str, ids: np.ndarray | Sequence[int], values: np.ndarray) -> None:
        """Set `target[ids]` per frame; `values` [B, 1 or len(ids), ...] (broadcast)."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        values = np.asarray(values)
        shape = (values.shape[0], len(ids), *values.shape[2:])
        self.writes.append((target, ids, np.broadcast_to(values, shape)))


class Prop:
    """A rigid group of world geoms (a parked car, a cone) moved together per frame.

    The MJCF builds each prop around the world origin; `Prop` records the parts' poses there so
    `poses` can place them about other anchors and yaws (written to `data.geom_xpos/xmat`: the
    scenes never run kinematics, so nothing overwrites them). Hidden props go to a geom group
    that the scenes do not draw.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, ids: np.ndarray) -> None:
        if len(ids) == 0:
            raise ValueError("a prop needs at least one geom")
        self.ids = np.asarray(ids, dtype=np.int64)
        self.local_pos = data.geom_xpos[self.ids].copy()  # [G, 3]
        self.local_mat = data.geom_xmat[self.ids].reshape(-1, 3, 3).copy()  # [G, 3, 3]

    def poses(self, anchor: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Part positions [B, G, 3] and rotations [B, G, 9] for anchors [B, 3] and yaws [B]."""
        r = yaw_matrices(yaw)  # [B, 3, 3]
        pos = np.einsum("bij,gj->bgi", r, self.local_pos) + anchor[:, None, :]
        mat = np.einsum("bij,gjk->bgik", r, self.local_mat).reshape(len(yaw), -1, 9)
        return pos, mat


# ---- scenes ----------------------------------------------------------------------------------------
class Scene(ABC):
    """One MuJoCo world plus the rules mapping (state, omega) to a camera pose and a look.

    Subclasses build the MJCF (`build_xml`), draw omega (`sample_omega`, a dict of [n, ...]
    tensors; all scenes of one `Camera` share the keys) and turn a batch into `Frames` (`plan`).
    """

    camera_name = "eye"

    def __init__(self) -> None:
        self.model = mujoco.MjModel.from_xml_string(self.build_xml())
        self.data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self.data)
        self.cam_id = self.model.camera(self.camera_name).id
        self.sun_id = self.model.light("sun").id
        self._names = [self.model.geom(i).name for i in range(self.model.ngeom)]
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self._option = mujoco.MjvOption()
        self._option.geomgroup[HIDDEN_GROUP] = 0
        self._vcam = mujoco.MjvCamera()
        self._vcam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._vcam.fixedcamid = self.cam_id
        extent = self.model.stat.extent
        self.znear = float(self.model.vis.map.znear * extent)
        self.zfar = float(self.model.vis.map.zfar * extent)

    # -- to implement --------------------------------------------------------------------------
    @abstractmethod
    def build_xml(self) -> str:
        """The scene's MJCF text."""

    @abstractmethod
    def sample_omega(self, n: int, generator: torch.Generator) -> dict[str, Tensor]:
        """n perceptual environments (one per image)."""

    @abstractmethod
    def plan(self, states: np.ndarray, omega: dict[str, np.ndarray]) -> Frames:
        """Per-frame settings for states [B, d] (float64) and omega (numpy, batch first)."""

    # -- shared pieces -------------------------------------------------------------------------
    def geom_ids(self, prefix: str, required: bool = True) -> np.ndarray:
        """Ids of the geoms named `<prefix>_<...>` (an error when none and `required`)."""
        ids = [i for i, n in enumerate(self._names) if n.startswith(prefix + "_")]
        if not ids and required:
            raise ValueError(f"{type(self).__name__}: no geoms named {prefix}_*")
        return np.array(ids, dtype=np.int64)

    def prop(self, prefix: str) -> Prop:
        return Prop(self.model, self.data, self.geom_ids(prefix))

    def material_id(self, name: str) -> int:
        return self.model.material(name).id

    def renderer(self, height: int, width: int) -> mujoco.Renderer:
        key = (height, width)
        if key not in self._renderers:
            rend = mujoco.Renderer(self.model, height, width)
            flags = rend.scene.flags
            flags[mujoco.mjtRndFlag.mjRND_FOG] = False
            flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
            flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False
            self._renderers[key] = rend
        return self._renderers[key]

    def _resolve(self, writes: list) -> list:
        """Merge the writes per target array (one fancy assignment per array and frame)."""
        merged: dict[str, tuple[list, list]] = {}
        for target, ids, values in writes:
            ids_list, values_list = merged.setdefault(target, ([], []))
            ids_list.append(ids)
            values_list.append(values)
        out = []
        for target, (ids_list, values_list) in merged.items():
            array = getattr(self.model if hasattr(self.model, target) else self.data, target)
            values = np.concatenate(values_list, axis=1).astype(array.dtype, copy=False)
            out.append((array, np.concatenate(ids_list), values))
        return out

    def _apply(self, frames: Frames, i: int) -> None:
        m, d, c = self.model, self.data, self.cam_id
        d.cam_xpos[c] = frames.cam_pos[i]
        d.cam_xmat[c] = frames.cam_mat[i]
        m.cam_fovy[c] = frames.fovy[i]
        d.light_xdir[self.sun_id] = frames.light_dir[i]
        m.light_diffuse[self.sun_id] = frames.light_diffuse[i]
        m.vis.headlight.ambient[:] = frames.ambient[i]
        for array, ids, values in frames.resolved:
            array[ids] = values[i]

    def render_frames(
        self,
        states: np.ndarray,
        omega: dict[str, np.ndarray],
        height: int,
        width: int,
        tiles: int = 1,
        gray: bool = False,
    ) -> np.ndarray:
        """Frames for states [B, d] and omega (numpy dict): RGB [B, height, width, 3] uint8, or
        with `gray` luma [B, height, width] float32 in [0, 255] (haze blended in gray, which
        equals the luma of the blended colour since both are linear).

        `tiles` frames are drawn side by side into one framebuffer and read back at once.
        """
        n = states.shape[0]
        max_width, max_height = self.model.vis.global_.offwidth, self.model.vis.global_.offheight
        if width > max_width or height > max_height:
            raise ValueError(
                f"{type(self).__name__}: frame {width}x{height} exceeds the offscreen buffer "
                f"{max_width}x{max_height}"
            )
        frames = self.plan(states, omega)
        frames.resolved = self._resolve(frames.writes)
        tiles = max(1, min(tiles, max_width // width))  # one renderer per frame size
        rend = self.renderer(height, width * tiles)
        rend._gl_context.make_current()
        ctx, scn = rend._mjr_context, rend.scene
        groups = -(-n // tiles)
        # read-backs land in a tiled layout [group, row, tile * width]; frames are cut out once
        big_rgb = np.empty((groups, height, width * tiles, 3), dtype=np.uint8)
        big_depth = np.zeros((groups, height, width * tiles), dtype=np.float32)
        cat = mujoco.mjtCatBit.mjCAT_ALL.value
        for k in range(groups):
            count = min(tiles, n - k * tiles)
            for t in range(count):
                self._apply(frames, k * tiles + t)
                mujoco.mjv_updateScene(
                    self.model, self.data, self._option, None, self._vcam, cat, scn
                )
                mujoco.mjr_render(mujoco.MjrRect(t * width, 0, width, height), scn, ctx)
            used = mujoco.MjrRect(0, 0, width * count, height)
            if count == tiles:
                mujoco.mjr_readPixels(big_rgb[k], big_depth[k], used, ctx)
            else:  # a partial read needs buffers of its own size
                part_rgb = np.empty((height, width * count, 3), dtype=np.uint8)
                part_depth = np.empty((height, width * count), dtype=np.float32)
                mujoco.mjr_readPixels(part_rgb, part_depth, used, ctx)
                big_rgb[k, :, : width * count] = part_rgb
                big_depth[k, :, : width * count] = part_depth
        # per-frame haze parameters in the tiled layout [group, 1, tile, 1]
        pad = groups * tiles - n
        inv_vis = np.pad(1.0 / frames.visibility, (0, pad), constant_values=1.0)
        inv_vis = inv_vis.astype(np.float32).reshape(groups, 1, tiles, 1)
        tiled = (groups, height, tiles, width)
        fog = self._fog(big_depth, inv_vis.reshape(groups, 1, tiles, 1), tiled)
        haze_rgb = np.pad(frames.haze, ((0, pad), (0, 0))).astype(np.float32) * 255.0
        if gray:
            luma = (big_rgb.astype(np.float32) @ _GRAY).reshape(tiled)
            haze = (haze_rgb @ _GRAY).reshape(groups, 1, tiles, 1)
            luma += (haze - luma) * fog
            return _untile(luma, n)
        out = big_rgb.astype(np.float32).reshape(*tiled, 3)
        out += (haze_rgb.reshape(groups, 1, tiles, 1, 3) - out) * fog[..., None]
        return _untile((out + 0.5).astype(np.uint8), n)

    def _fog(self, depth: np.ndarray, inv_vis: np.ndarray, shape: tuple) -> np.ndarray:
        """Haze weight per pixel (in `shape`): eye-space distance / visibility, clipped to 1
        (linear fog); the empty background (the sky) gets 1."""
        near, far = self.znear, self.zfar
        # MuJoCo's reversed-Z depth map (as in mujoco.Renderer's depth rendering)
        c_coef = np.float32(0.5 * (far + near) / (far - near) - 0.5)
        d_coef = np.float32(far * near / (far - near))
        depth = depth.reshape(shape)
        fog = d_coef / (depth + c_coef)
        fog *= inv_vis
        np.minimum(fog, np.float32(1.0), out=fog)
        fog[depth <= 0.0] = 1.0
        return fog

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()


def _untile(tiled: np.ndarray, n: int) -> np.ndarray:
    """[group, row, tile, col, ...] read-back layout (bottom row first) -> n frames
    [n, row, col, ...] top row first."""
    groups, height, tiles, width = tiled.shape[:4]
    frames = tiled.swapaxes(1, 2).reshape(groups * tiles, height, width, *tiled.shape[4:])
    return np.ascontiguousarray(frames[:n, ::-1])


# ---- the camera --------------------------------------------------------------------------------------
OmegaAdvance = Callable[[TensorDict, Tensor, Tensor], TensorDict]


class Camera:
    """The true camera h(s, omega) of a task: images [B, 1, H, W] in [-1, 1].

    Args:
        scenes: the worlds (same class, same omega keys); `scene_index(states)` picks one per
            state (default: the first).
        image_shape: (1, H, W) of the output.
        factor: render at (H * factor, W * factor) and average factor x factor blocks.
        noise_std: range of the per-image sensor-noise standard deviation (in [-1, 1] units).
        advance: how omega evolves along a trajectory (e.g. progress along the road).
        tiles: frames per framebuffer read.
    """

    def __init__(
        self,
        scenes: Sequence[Scene],
        image_shape: Sequence[int],
        *,
        factor: int = 4,
        scene_index: Callable[[Tensor], Tensor] | None = None,
        noise_std: tuple[float, float] = (0.0, 0.03),
        advance: OmegaAdvance | None = None,
        tiles: int = 16,
    ) -> None:
        if len(image_shape) != 3 or int(image_shape[0]) != 1:
            raise ValueError(f"camera image_shape must be (1, H, W), got {tuple(image_shape)}")
        if factor < 1:
            raise ValueError(f"render factor must be >= 1, got {factor}")
        if not scenes:
            raise ValueError("a camera needs at least one scene")
        self.scenes = list(scenes)
        self.image_shape = tuple(int(x) for x in image_shape)
        self.factor = int(factor)
        self._scene_index = scene_index
        self.noise_std = (float(noise_std[0]), float(noise_std[1]))
        self._advance = advance
        self.tiles = int(tiles)

    @property
    def render_size(self) -> tuple[int, int]:
        """(height, width) of the rendered frames before downsampling."""
        return self.image_shape[1] * self.factor, self.image_shape[2] * self.factor

    # ---- omega ---------------------------------------------------------------------------------
    def sample_omega(self, n: int, generator: torch.Generator) -> TensorDict:
        """n perceptual environments: the scene's look plus the sensor-noise draw."""
        parts = self.scenes[0].sample_omega(n, generator)
        parts["noise_std"] = uniform(n, *self.noise_std, generator)
        parts["noise_seed"] = torch.randint(0, 2**62, (n,), generator=generator)
        return TensorDict(parts, batch_size=[n])

    def advance_omega(self, omega: TensorDict, s: Tensor, s_next: Tensor) -> TensorDict:
        """omega for the next frame of a trajectory (fresh noise is the caller's job)."""
        return omega if self._advance is None else self._advance(omega, s, s_next)

    def scene_index(self, states: Tensor) -> Tensor:
        if self._scene_index is None:
            return torch.zeros(states.shape[0], dtype=torch.long)
        idx = self._scene_index(states).long().cpu()
        if bool(((idx < 0) | (idx >= len(self.scenes))).any()):
            raise ValueError(f"scene index out of range 0..{len(self.scenes) - 1}")
        return idx

    # ---- rendering -----------------------------------------------------------------------------
    def render_rgb(
        self, states: Tensor, omega: TensorDict, size: tuple[int, int] | None = None
    ) -> np.ndarray:
        """RGB frames [B, h, w, 3] uint8 (default: the render size), before sensor noise."""
        return self._frames(states, omega, size or self.render_size, gray=False)

    def render_gray(self, states: Tensor, omega: TensorDict) -> np.ndarray:
        """Luma frames [B, h, w] float32 in [0, 255] at the render size, before noise."""
        return self._frames(states, omega, self.render_size, gray=True)

    def _frames(
        self, states: Tensor, omega: TensorDict, size: tuple[int, int], gray: bool
    ) -> np.ndarray:
        height, width = size
        if states.ndim != 2:
            raise ValueError(f"states must be [B, state_dim], got {tuple(states.shape)}")
        if omega.batch_size != torch.Size([states.shape[0]]):
            raise ValueError(f"omega batch {tuple(omega.batch_size)} != {states.shape[0]} states")
        s = states.detach().to("cpu", torch.float64).numpy()
        om = {k: v.detach().cpu().numpy() for k, v in omega.items()}
        shape = (s.shape[0], height, width) if gray else (s.shape[0], height, width, 3)
        out = np.empty(shape, dtype=np.float32 if gray else np.uint8)
        idx = self.scene_index(states)
        for k, scene in enumerate(self.scenes):
            sel = (idx == k).nonzero().flatten().numpy()
            if sel.size == 0:
                continue
            sub = {key: val[sel] for key, val in om.items()}
            out[sel] = scene.render_frames(s[sel], sub, height, width, self.tiles, gray=gray)
        return out

    def render(
        self,
        states: Tensor,
        generator: torch.Generator | None = None,
        omega: TensorDict | None = None,
    ) -> Tensor:
        """Images [B, 1, H, W] in [-1, 1] (float32, on the states' device).

        Either pass `omega` (one per state, e.g. from `sample_omega`) or a `generator` to draw it.
        """
        if omega is None:
            if generator is None:
                raise ValueError("Camera.render needs a generator or an explicit omega")
            omega = self.sample_omega(states.shape[0], generator)
        images = self.downsample(self.render_gray(states, omega))
        images = self._add_noise(images, omega)
        return images.to(states.device)

    def downsample(self, luma: np.ndarray) -> Tensor:
        """Luma [B, h*f, w*f] in [0, 255] -> area averages of f x f blocks in [-1, 1],
        [B, 1, h, w] float32."""
        f = self.factor
        small = np.zeros((luma.shape[0], *self.image_shape[1:]), dtype=np.float32)
        for i in range(f):  # f * f strided adds beat a reduction over two small axes
            for j in range(f):
                small += luma[:, i::f, j::f]
        small *= np.float32(2.0 / (255.0 * f * f))
        small -= np.float32(1.0)
        return torch.from_numpy(small).unsqueeze(1)

    def to_image(self, rgb: np.ndarray) -> Tensor:
        """uint8 RGB [B, h*f, w*f, 3] -> grayscale, area-downsampled, [-1, 1] (e.g. a user's
        higher-resolution frames)."""
        return self.downsample(np.asarray(rgb).astype(np.float32) @ _GRAY)

    def _add_noise(self, images: Tensor, omega: TensorDict) -> Tensor:
        std = omega["noise_std"].detach().cpu().to(torch.float32)
        if not bool((std > 0).any()):
            return images
        noise = torch.empty_like(images)
        g = torch.Generator()
        for i, seed in enumerate(omega["noise_seed"].cpu().tolist()):
            g.manual_seed(int(seed))
            noise[i].normal_(generator=g)
        return (images + std.view(-1, 1, 1, 1) * noise).clamp_(-1.0, 1.0)

    def close(self) -> None:
        for scene in self.scenes:
            scene.close()
