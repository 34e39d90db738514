"""The scenes' MJCF, built with `dm_control.mjcf` so their layout can follow parameters.

`Mjcf` wraps an `mjcf.RootElement` with what the scenes need: textures (MuJoCo's builtin
checker/gradient/flat with random marks), materials, static geoms, one directional light and
the visual settings, plus merged meshes (`MeshBatch`). `Mjcf.xml()` returns the model text
(`mjcf_model` the element tree, for `dm_control.mjcf.Physics.from_mjcf_model`). Attribute
values go in as MJCF text (`fmt`: 5 significant digits), so the compiled model does not depend
on how dm_control prints numbers.

Speed: the software renderer (Mesa llvmpipe) pays per draw call and per triangle, so static
scenery of one colour is merged into one mesh (`Mjcf.batch`: boxes, roofs, cylinders, cones,
low-poly ellipsoids with explicit faces and normals), and primitive tessellation is kept low.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from pathlib import Path

import yaml
from dm_control import mjcf

Vec = Sequence[float]

#: each scene's textures and materials, as data (one line each)
APPEARANCE_FILE = Path(__file__).with_name("appearance.yaml")


@functools.cache
def appearance_table() -> dict[str, dict[str, dict[str, dict]]]:
    """{scene: {"textures": {name: attrs}, "materials": {name: attrs}}} from APPEARANCE_FILE."""
    return yaml.safe_load(APPEARANCE_FILE.read_text())


def fmt(value: object) -> str:
    """MJCF attribute text: numbers with 5 significant digits, sequences space-separated."""
    if isinstance(value, str):
        return value
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return f"{value:.5g}"
    return " ".join(fmt(v) for v in value)  # type: ignore[union-attr]


def yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of a rotation by `yaw` about the world z axis."""
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def breaks(lo: float, hi: float, fine: tuple[float, float], fine_cell: float, cell: float):
    """Sorted x breaks from lo to hi: `fine_cell` apart inside `fine`, `cell` apart outside.

    Fog is interpolated across triangles and goes wrong on triangles that reach behind the
    camera, so surfaces are cut finely where the camera can be and coarsely elsewhere.
    """
    out: list[float] = []
    for a, b, step in ((lo, fine[0], cell), (fine[0], fine[1], fine_cell), (fine[1], hi, cell)):
        if b <= a:
            continue
        n = max(1, math.ceil((b - a) / step))
        out += [a + (b - a) * k / n for k in range(n)]
    return [*out, hi]


class Mjcf:
    """Accumulates assets and world geoms; every geom gets a unique name."""

    def __init__(self, model_name: str, *, offwidth: int = 640, offheight: int = 480) -> None:
        self.root = mjcf.RootElement(model=model_name)
        self.root.compiler.angle = "radian"
        self.root.option.timestep = "0.01"
        getattr(self.root.visual, "global").set_attributes(
            offwidth=str(offwidth), offheight=str(offheight)
        )
        self.root.visual.quality.set_attributes(
            shadowsize="0", offsamples="0", numslices="10", numstacks="5", numquads="1"
        )
        self._count: dict[str, int] = {}
        self.geom_names: list[str] = []
        self._batches: dict[str, MeshBatch] = {}
        self._flushed: set[str] = set()

    @classmethod
    def scene(
        cls, model_name: str, appearance: str, *, near: float, far: float, extent: float
    ) -> Mjcf:
        """A scene's start: 2048 x 1024 offscreen buffer, clipping planes, the ambient headlight,
        the `appearance` table's textures and materials, the sun and the camera."""
        m = cls(model_name, offwidth=2048, offheight=1024)
        m.set_view(near=near, far=far, extent=extent)
        m.headlight()
        m.appearance(appearance)
        m.sun()
        m.camera()
        return m

    # ---- visual ------------------------------------------------------------------------------
    def set_view(self, *, near: float, far: float, extent: float = 100.0) -> None:
        """Clipping planes in metres (MuJoCo stores them as fractions of the model extent)."""
        self.root.statistic.set_attributes(extent=fmt(extent), center="0 0 0")
        self.root.visual.map.set_attributes(
            znear=fmt(near / extent), zfar=fmt(far / extent), haze="0"
        )

    def headlight(self, ambient: float = 0.3) -> None:
        """The camera headlight only contributes ambient light (set per frame from omega)."""
        self.root.visual.headlight.set_attributes(
            ambient=fmt((ambient,) * 3), diffuse="0 0 0", specular="0 0 0"
        )

    # ---- assets ------------------------------------------------------------------------------
    def appearance(self, scene: str) -> None:
        """Add `scene`'s textures, then its materials, from `appearance.yaml` in its order."""
        table = appearance_table()
        if scene not in table:
            raise KeyError(f"no scene {scene!r} in {APPEARANCE_FILE.name}; known: {sorted(table)}")
        for name, attrs in table[scene].get("textures", {}).items():
            self.texture(name, **attrs)
        for name, attrs in table[scene].get("materials", {}).items():
            self.material(name, **attrs)

    def texture(
        self,
        name: str,
        *,
        builtin: str = "flat",
        rgb1: Vec = (0.5, 0.5, 0.5),
        rgb2: Vec = (0.5, 0.5, 0.5),
        size: int = 64,
        mark: str | None = None,
        markrgb: Vec = (1.0, 1.0, 1.0),
        random: float = 0.0,
        kind: str = "2d",
    ) -> str:
        marked = mark is not None  # the mark's colour and noise only go with a mark
        return self._asset(
            "texture", name=name, type=kind, builtin=builtin, rgb1=rgb1, rgb2=rgb2, width=size,
            height=size, mark=mark, markrgb=markrgb if marked else None,
            random=random if marked else None,
        )  # fmt: skip

    def material(
        self,
        name: str,
        *,
        texture: str | None = None,
        rgba: Vec = (1.0, 1.0, 1.0, 1.0),
        texrepeat: Vec = (1.0, 1.0),
        texuniform: bool = False,
        specular: float = 0.05,
        shininess: float = 0.1,
        emission: float = 0.0,
        reflectance: float = 0.0,
    ) -> str:
        textured = texture is not None  # the texture's tiling only goes with a texture
        return self._asset(
            "material", name=name, rgba=rgba, specular=specular, shininess=shininess,
            emission=emission, reflectance=reflectance, texture=texture,
            texrepeat=texrepeat if textured else None, texuniform=texuniform if textured else None,
        )  # fmt: skip

    def _asset(self, kind: str, **attrs: object) -> str:
        """Add one `kind` element to the assets, its attributes as MJCF text (None: left out),
        and return its name."""
        self.root.asset.add(kind, **{k: fmt(v) for k, v in attrs.items() if v is not None})
        return str(attrs["name"])

    def mesh(self, name: str, vertices: Sequence[Vec]) -> str:
        """A convex mesh from its vertices (MuJoCo takes the convex hull)."""
        flat = [c for v in vertices for c in v]
        self.root.asset.add("mesh", name=name, vertex=fmt(flat))
        return name

    # ---- world -------------------------------------------------------------------------------
    def sun(self) -> None:
        """One directional light without shadows (shadows cost ~40x per frame here)."""
        self.root.worldbody.add(
            "light",
            name="sun",
            directional="true",
            castshadow="false",
            pos="0 0 100",
            dir="0.3 0.2 -1",
            diffuse="0.7 0.7 0.7",
            specular="0 0 0",
            ambient="0 0 0",
        )

    def camera(self, name: str = "eye", fovy: float = 45.0) -> None:
        self.root.worldbody.add("camera", name=name, pos="0 0 1", fovy=fmt(fovy), mode="fixed")

    def geom(
        self,
        prefix: str,
        kind: str,
        pos: Vec,
        size: Vec | None = None,
        *,
        material: str | None = None,
        rgba: Vec | None = None,
        yaw: float = 0.0,
        quat: Vec | None = None,
        mesh: str | None = None,
    ) -> str:
        """A static, non-colliding world geom named `<prefix>_<i>`; returns its name."""
        i = self._count.get(prefix, 0)
        self._count[prefix] = i + 1
        name = f"{prefix}_{i}"
        attrs = {
            "name": name,
            "type": kind,
            "pos": fmt(pos),
            "contype": "0",
            "conaffinity": "0",
        }
        if size is not None:
            attrs["size"] = fmt(size)
        if mesh is not None:
            attrs["mesh"] = mesh
        if material is not None:
            attrs["material"] = material
        if rgba is not None:
            attrs["rgba"] = fmt(rgba)
        if quat is not None:
            attrs["quat"] = fmt(quat)
        elif yaw:
            attrs["quat"] = fmt(yaw_quat(yaw))
        self.root.worldbody.add("geom", **attrs)
        self.geom_names.append(name)
        return name

    def box(self, prefix: str, lo: Vec, hi: Vec, **kw) -> str:
        """An axis-aligned box given by its corners (yaw rotates it about its centre)."""
        centre = [(a + b) / 2 for a, b in zip(lo, hi)]
        half = [abs(b - a) / 2 for a, b in zip(lo, hi)]
        return self.geom(prefix, "box", centre, half, **kw)

    def batch(self, name: str, rgba: Vec = (1, 1, 1, 1), material: str | None = None) -> MeshBatch:
        """The merged static mesh `name` (one colour or one material), created on first use."""
        if name in self._flushed:
            raise RuntimeError(f"mesh batch {name!r} was already written by xml()")
        if name not in self._batches:
            self._batches[name] = MeshBatch(name, tuple(rgba), material)
        return self._batches[name]

    @property
    def mjcf_model(self) -> mjcf.RootElement:
        """The finished element tree (the merged meshes added once, at the end)."""
        for b in self._batches.values():
            if b.name in self._flushed or not b.faces:
                continue
            self.root.asset.add("mesh", **b.mesh_attrs())
            attrs = {"name": f"{b.name}_0", "type": "mesh", "mesh": b.name}
            if b.material is not None:
                attrs["material"] = b.material
            else:
                attrs["rgba"] = fmt(b.rgba)
            self.root.worldbody.add("geom", **attrs, contype="0", conaffinity="0")
            self._flushed.add(b.name)
        return self.root

    def xml(self) -> str:
        return self.mjcf_model.to_xml_string()


class MeshBatch:
    """Triangles of one colour with flat (or given) normals, written as one MJCF mesh.

    Every face gets its own vertices so each keeps its normal (flat shading); faces are wound
    so that they face along their normal (MuJoCo culls back faces).

    OpenGL fog (the haze) is computed per vertex and clamped, so large surfaces are split into
    cells no longer than the shortest visibility (`grid`). Textured batches (a `material` with a
    texture) need texture coordinates: only `grid` makes them, from world x, y.
    """

    def __init__(self, name: str, rgba: tuple[float, ...], material: str | None = None) -> None:
        self.name = name
        self.rgba = rgba
        self.material = material
        self.vertices: list[tuple[float, float, float]] = []
        self.normals: list[tuple[float, float, float]] = []
        self.texcoords: list[tuple[float, float]] = []
        self.faces: list[tuple[int, int, int]] = []

    def polygon(self, loop: Sequence[Vec], normal: Vec | None = None) -> None:
        """A planar convex polygon (fan-triangulated); the normal defaults to the loop's."""
        pts = [tuple(float(c) for c in p) for p in loop]
        n = _normal(pts) if normal is None else _unit(normal)
        self._fan(pts, [n] * len(pts), n)

    def textured_polygon(self, loop: Sequence[Vec], inside: Vec, tex_size: float = 1.0) -> None:
        """A planar convex polygon facing away from `inside`, with texture coordinates along
        its own plane."""
        pts = [tuple(float(c) for c in p) for p in loop]
        n = _normal(pts)
        if _dot(n, _sub(pts[0], inside)) < 0:
            n = (-n[0], -n[1], -n[2])
        e1 = _unit(_sub(pts[1], pts[0]))
        e2 = _cross(n, e1)
        uv = [
            (_dot(_sub(p, pts[0]), e1) / tex_size, _dot(_sub(p, pts[0]), e2) / tex_size)
            for p in pts
        ]
        base = len(self.vertices)
        self._fan(pts, [n] * len(pts), n)
        self.texcoords += uv
        assert len(self.texcoords) == base + len(pts)

    def grid(
        self, xs: Sequence[float], ys: Sequence[float], z: float, tex_size: float = 10.0
    ) -> None:
        """An upward-facing horizontal surface at height z, one quad per (xs, ys) cell, with
        texture coordinates x / tex_size, y / tex_size."""
        xs, ys = [float(x) for x in xs], [float(y) for y in ys]
        for i in range(len(xs) - 1):
            for j in range(len(ys) - 1):
                loop = [
                    (xs[i], ys[j], z),
                    (xs[i + 1], ys[j], z),
                    (xs[i + 1], ys[j + 1], z),
                    (xs[i], ys[j + 1], z),
                ]
                self._fan(loop, [(0.0, 0.0, 1.0)] * 4, (0.0, 0.0, 1.0), tex_size)

    def strip(self, xs: Sequence[float], y0: float, y1: float, z: float, tex: float = 10.0):
        """A flat band y in [y0, y1] at height z, split at the x breaks `xs`."""
        self.grid(xs, [min(y0, y1), max(y0, y1)], z, tex)

    def _fan(self, pts: list, normals: list, facing: Vec, tex_size: float | None = None) -> None:
        base = len(self.vertices)
        self.vertices += pts
        self.normals += [tuple(x) for x in normals]
        if tex_size is not None:
            self.texcoords += [(p[0] / tex_size, p[1] / tex_size) for p in pts]
        for k in range(1, len(pts) - 1):
            a, b, c = base, base + k, base + k + 1
            if _dot(_cross(_sub(pts[k], pts[0]), _sub(pts[k + 1], pts[0])), facing) < 0:
                b, c = c, b
            self.faces.append((a, b, c))

    def box(self, lo: Vec, hi: Vec, yaw: float = 0.0) -> None:
        """An axis-aligned box (rotated by `yaw` about its vertical centre line)."""
        (x0, y0, z0), (x1, y1, z1) = lo, hi
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        rot = _yaw_fn(yaw, cx, cy)
        corners = {
            (i, j, k): rot((x0, x1)[i], (y0, y1)[j], (z0, z1)[k])
            for i in (0, 1)
            for j in (0, 1)
            for k in (0, 1)
        }
        faces = [
            [(0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)],  # top
            [(0, 0, 0), (0, 1, 0), (1, 1, 0), (1, 0, 0)],  # bottom
            [(1, 0, 0), (1, 1, 0), (1, 1, 1), (1, 0, 1)],
            [(0, 0, 0), (0, 0, 1), (0, 1, 1), (0, 1, 0)],
            [(0, 1, 0), (0, 1, 1), (1, 1, 1), (1, 1, 0)],
            [(0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)],
        ]
        centre = rot(cx, cy, (z0 + z1) / 2)
        for f in faces:
            loop = [corners[c] for c in f]
            self._outward(loop, centre)

    def roof(self, centre: Vec, half_x: float, half_y: float, height: float, yaw: float = 0.0):
        """A gable roof (triangular prism along the local x axis) standing on `centre`."""
        cx, cy, z = centre
        rot = _yaw_fn(yaw, cx, cy)
        a = [
            rot(cx + sx * half_x, cy + sy * half_y, z)
            for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))
        ]
        r0, r1 = rot(cx - half_x, cy, z + height), rot(cx + half_x, cy, z + height)
        mid = rot(cx, cy, z + height / 3)
        for loop in (
            [a[0], a[1], r1, r0],
            [a[3], a[2], r1, r0],
            [a[0], a[3], r0],
            [a[1], a[2], r1],
        ):
            self._outward(loop, mid)

    def cylinder(self, base: Vec, radius: float, height: float, sides: int = 8) -> None:
        """A vertical n-gon prism standing on `base`."""
        self.cone(base, radius, height, sides, top_radius=radius)

    def cone(
        self, base: Vec, radius: float, height: float, sides: int = 8, top_radius: float = 0.0
    ) -> None:
        """A vertical (truncated) cone standing on `base`, with smooth side normals."""
        x, y, z = base
        ang = [2 * math.pi * k / sides for k in range(sides)]
        bot = [(x + radius * math.cos(a), y + radius * math.sin(a), z) for a in ang]
        top = [
            (x + top_radius * math.cos(a), y + top_radius * math.sin(a), z + height) for a in ang
        ]
        slope = (radius - top_radius) / height
        for k in range(sides):
            k2 = (k + 1) % sides
            a, b = ang[k], ang[k2]
            if top_radius > 0:
                loop = [bot[k], bot[k2], top[k2], top[k]]
                nrm = [_unit((math.cos(t), math.sin(t), slope)) for t in (a, b, b, a)]
            else:
                loop = [bot[k], bot[k2], (x, y, z + height)]
                mid_a = (a + b) / 2
                nrm = [_unit((math.cos(t), math.sin(t), slope)) for t in (a, b, mid_a)]
            facing = _unit((math.cos((a + b) / 2), math.sin((a + b) / 2), slope))
            self._fan(loop, nrm, facing)
        self.polygon(bot[::-1], (0, 0, -1))
        if top_radius > 0:
            self.polygon(top, (0, 0, 1))

    def ellipsoid(self, centre: Vec, radii: Vec, slices: int = 8, stacks: int = 5) -> None:
        """A low-poly ellipsoid with smooth normals (tree crowns, bushes, hills)."""
        cx, cy, cz = centre
        rx, ry, rz = radii

        def point(i: int, j: int) -> tuple[tuple[float, float, float], Vec]:
            th = math.pi * i / stacks - math.pi / 2
            ph = 2 * math.pi * j / slices
            u = (math.cos(th) * math.cos(ph), math.cos(th) * math.sin(ph), math.sin(th))
            p = (cx + rx * u[0], cy + ry * u[1], cz + rz * u[2])
            return p, _unit((u[0] / rx, u[1] / ry, u[2] / rz))

        for i in range(stacks):
            for j in range(slices):
                quad = [point(i, j), point(i, j + 1), point(i + 1, j + 1), point(i + 1, j)]
                if i == 0:
                    quad = [quad[0], quad[2], quad[3]]
                elif i == stacks - 1:
                    quad = quad[:3]
                pts, nrm = [q[0] for q in quad], [q[1] for q in quad]
                face_c = tuple(sum(p[k] for p in pts) / len(pts) for k in range(3))
                self._fan(pts, nrm, _sub(face_c, centre))

    def _outward(self, loop: list, inside: Vec) -> None:
        n = _normal(loop)
        if _dot(n, _sub(loop[0], inside)) < 0:
            n = tuple(-c for c in n)
        self._fan(loop, [n] * len(loop), n)

    def mesh_attrs(self) -> dict[str, str]:
        flat = lambda rows: " ".join(f"{c:.7g}" for r in rows for c in r)  # noqa: E731
        attrs = {
            "name": self.name,
            "vertex": flat(self.vertices),
            "normal": flat(self.normals),
            "face": " ".join(str(i) for f in self.faces for i in f),
            "inertia": "shell",
        }
        if self.texcoords:
            if len(self.texcoords) != len(self.vertices):
                raise ValueError(f"mesh {self.name}: texture coordinates only from grid()")
            attrs["texcoord"] = flat(self.texcoords)
        return attrs


def _sub(a: Vec, b: Vec) -> tuple[float, float, float]:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _dot(a: Vec, b: Vec) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a: Vec, b: Vec) -> tuple[float, float, float]:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _unit(v: Vec) -> tuple[float, float, float]:
    n = math.sqrt(_dot(v, v)) or 1.0
    return (v[0] / n, v[1] / n, v[2] / n)


def _normal(pts: Sequence[Vec]) -> tuple[float, float, float]:
    return _unit(_cross(_sub(pts[1], pts[0]), _sub(pts[2], pts[0])))


def _yaw_fn(yaw: float, cx: float, cy: float):
    c, s = math.cos(yaw), math.sin(yaw)

    def rot(x: float, y: float, z: float) -> tuple[float, float, float]:
        dx, dy = x - cx, y - cy
        return (cx + c * dx - s * dy, cy + s * dx + c * dy, z)

    return rot
