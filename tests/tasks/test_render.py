"""The true cameras: shapes, determinism, omega changes the image, the state moves it as it
should (lateral offset and heading shift the scene sideways; the drone nears the obstacle)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from spvt_rl.tasks import make_task
from spvt_rl.tasks.scenes.path import paint_palette
from tests.tasks import scene_reference

NAMES = ("taxi", "lane", "minicity", "drone")


@pytest.fixture(scope="module")
def setups():
    """One task and camera per name, built once for the module."""
    out = {}
    for name in NAMES:
        task = make_task({"name": name})
        out[name] = (task, task.make_camera())
    yield out
    for _, camera in out.values():
        camera.close()


def _quiet(camera, n, seed):
    """n copies of one omega without sensor noise or distractors."""
    omega = camera.sample_omega(1, torch.Generator().manual_seed(seed))
    omega["props"][:] = 1.0  # u >= p_show: every distractor hidden
    omega["noise_std"][:] = 0.0
    return omega.expand(n).clone()


def _gray(rgb: np.ndarray) -> np.ndarray:
    return rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], dtype=np.float32)


def _shift(a: np.ndarray, b: np.ndarray, k: int = 16) -> int:
    """Horizontal shift s (pixels) that best aligns b[:, x + s] with a[:, x]."""
    best, arg = -np.inf, 0
    for s in range(-k, k + 1):
        x, y = (a[:, : a.shape[1] - s], b[:, s:]) if s >= 0 else (a[:, -s:], b[:, : b.shape[1] + s])
        x, y = x - x.mean(), y - y.mean()
        c = (x * y).sum() / np.sqrt((x * x).sum() * (y * y).sum() + 1e-9)
        if c > best:
            best, arg = c, s
    return arg


@pytest.mark.parametrize("name", NAMES)
def test_images_shape_range_and_seed_determinism(setups, name):
    task, camera = setups[name]
    states = task.sample_data_states(5, torch.Generator().manual_seed(0))
    a = camera.render(states, torch.Generator().manual_seed(1))
    b = camera.render(states, torch.Generator().manual_seed(1))
    c = camera.render(states, torch.Generator().manual_seed(2))
    assert a.shape == (5, *task.image_shape) and a.dtype == torch.float32
    assert torch.isfinite(a).all() and a.min() >= -1 and a.max() <= 1
    assert torch.equal(a, b)
    assert (a - c).abs().mean() > 0.02
    # one batch or one state at a time: the same images (tiles differ by < 1 grey level)
    omega = camera.sample_omega(5, torch.Generator().manual_seed(3))
    whole = camera.render(states, omega=omega)
    single = torch.cat([camera.render(states[i : i + 1], omega=omega[i : i + 1]) for i in range(5)])
    assert (whole - single).abs().max() <= 2.0 / 255 + 1e-6


@pytest.mark.parametrize("name", NAMES)
def test_omega_changes_the_image_at_a_fixed_state(setups, name):
    task, camera = setups[name]
    state = task.sample_initial_states(1, torch.Generator().manual_seed(4)).repeat(8, 1)
    omega = camera.sample_omega(8, torch.Generator().manual_seed(5))
    images = camera.render(state, omega=omega).flatten(1)
    diff = (images[:, None] - images[None]).abs().mean(-1)
    off = diff[~torch.eye(8, dtype=torch.bool)]
    assert off.min() > 0.01, f"two omegas gave almost the same image ({off.min():.4f})"
    # each part of omega matters on its own
    base = _quiet(camera, 1, 6)
    ref = camera.render(state[:1], omega=base)
    for key, value in (
        ("ambient", lambda o: o["ambient"] * 0.3),
        ("sky", lambda o: 1.0 - o["sky"]),
        ("visibility", lambda o: o["visibility"] * 0 + 30.0),
        ("surface", lambda o: (o["surface"] + 0.5) % 1.0),
        ("jitter", lambda o: o["jitter"] * 0 + torch.tensor([0, 0, 0, 0, 0.05, 0.05])),
    ):
        other = base.clone()
        other[key] = value(base)
        changed = (camera.render(state[:1], omega=other) - ref).abs().mean()
        assert changed > 0.003, f"{name}: changing omega[{key!r}] left the image unchanged"
    noisy = base.clone()
    noisy["noise_std"][:] = 0.03
    n1 = camera.render(state[:1], omega=noisy)
    assert torch.equal(n1, camera.render(state[:1], omega=noisy))
    noisy["noise_seed"] += 1
    assert not torch.equal(n1, camera.render(state[:1], omega=noisy))
    assert (n1 - ref).std() == pytest.approx(0.03, rel=0.35)


def test_distractors_appear(setups):
    task, camera = setups["lane"]
    state = task.sample_initial_states(1, torch.Generator().manual_seed(0))
    base = _quiet(camera, 1, 7)
    shown = base.clone()
    shown["props"][..., 0] = 0.0  # every slot shown
    shown["props"][..., 1] = 0.2  # near
    diff = (
        camera.render_rgb(state, shown).astype(float) - camera.render_rgb(state, base)
    ).__abs__()
    assert diff.mean() > 1.0


@pytest.mark.parametrize("name", ("taxi", "lane", "minicity"))
@pytest.mark.parametrize("column", (0, 1))
def test_lateral_offset_and_heading_shift_the_scene_right(setups, name, column):
    """d up (vehicle moves left) or psi up (turns left): the ground shifts right in the image."""
    task, camera = setups[name]
    height = camera.scenes[0].camera.height
    step = 0.3 * height if column == 0 else 0.03
    g = torch.Generator().manual_seed(8)
    for trial in range(4):
        omega = _quiet(camera, 6, 100 + trial)
        states = task.sample_data_states(1, g).repeat(6, 1)
        states[:, 0] *= 0.4
        states[:, 1] *= 0.5
        states[:, column] += step * (torch.arange(6) - 2.5)
        gray = _gray(camera.render_rgb(states, omega, size=(96, 192)))
        shifts = [_shift(gray[i], gray[i + 1]) for i in range(5)]
        assert all(s > 0 for s in shifts), f"{name} trial {trial}: shifts {shifts}"


def test_drone_yaw_shifts_and_approach_grows_the_obstacle(setups):
    task, camera = setups["drone"]
    g = torch.Generator().manual_seed(9)
    for trial in range(3):
        omega = _quiet(camera, 6, 200 + trial)
        states = task.sample_initial_states(1, g).repeat(6, 1)
        states[:, 5] = 0.06 * (torch.arange(6) - 2.5)
        gray = _gray(camera.render_rgb(states, omega, size=(64, 64)))
        shifts = [_shift(gray[i], gray[i + 1]) for i in range(5)]
        assert all(s > 0 for s in shifts), f"yaw trial {trial}: shifts {shifts}"
        states = task.sample_initial_states(1, g).repeat(6, 1)
        states[:, 0] = torch.linspace(-2.0, 5.0, 6)
        rgb = camera.render_rgb(states, omega, size=(64, 64)).astype(float) + 1.0
        brick = ((rgb[..., 0] > 1.5 * rgb[..., 1]) & (rgb[..., 0] > 1.5 * rgb[..., 2])).sum((1, 2))
        assert (np.diff(brick) > 0).all(), f"obstacle pixels {brick.tolist()}"


def test_lane_towns_look_different_and_context_is_checked(setups):
    _, camera = setups["lane"]
    states = torch.zeros(4, 6)
    states[:, 2:] = torch.eye(4)
    images = camera.render(states, omega=_quiet(camera, 4, 10)).flatten(1)
    diff = (images[:, None] - images[None]).abs().mean(-1)
    assert diff[~torch.eye(4, dtype=torch.bool)].min() > 0.03
    states[0, 2:] = 0.0
    with pytest.raises(ValueError, match="one-hot"):
        camera.render(states, omega=_quiet(camera, 4, 10))


def test_camera_errors(setups):
    task, camera = setups["taxi"]
    states = task.sample_initial_states(3, torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="generator or an explicit omega"):
        camera.render(states)
    with pytest.raises(ValueError, match="omega batch"):
        camera.render(states, omega=camera.sample_omega(2, torch.Generator()))
    with pytest.raises(ValueError, match="states must be"):
        camera.render(states[0], omega=camera.sample_omega(3, torch.Generator()))


@pytest.mark.parametrize("task_name", scene_reference.TASKS)
def test_scenes_render_the_reference_frames(task_name: str) -> None:
    """The dm_control.mjcf scenes give the frames the hand-written MJCF gave (same states and
    omegas; up to one grey level of rendering noise)."""
    reference = np.load(scene_reference.REFERENCE)[task_name].astype(np.float32)
    frames = scene_reference.render_reference(task_name)
    assert frames.shape == reference.shape
    assert float(np.abs(np.rint(frames) - reference).max()) <= 1.0


def test_scene_builder_is_dm_control_mjcf() -> None:
    from dm_control import mjcf

    from spvt_rl.tasks.scenes.minicity import build_minicity_xml
    from spvt_rl.tasks.scenes.mjcf import Mjcf

    m = Mjcf("probe")
    m.sun()
    m.camera()
    m.box("wall", (0, 0, 0), (1, 1, 1), rgba=(1, 0, 0, 1))
    m.batch("ground").box((0, 0, -1), (2, 2, 0))
    assert isinstance(m.mjcf_model, mjcf.RootElement)
    physics = mjcf.Physics.from_mjcf_model(m.mjcf_model)
    assert physics.model.ngeom == 2 and physics.model.geom("wall_0").id >= 0
    with pytest.raises(RuntimeError, match="already written"):
        m.batch("ground")
    assert "<mujoco" in build_minicity_xml()


def test_scene_appearance_comes_from_the_table() -> None:
    """Textures and materials are data (`appearance.yaml`): a scene gets every entry of its
    table in order, and an unknown scene is an error that names it."""
    from spvt_rl.tasks.scenes.mjcf import Mjcf, appearance_table

    table = appearance_table()
    assert {"runway", "towns", "minicity", "neighbourhood"} <= set(table)
    m = Mjcf("probe")
    m.appearance("minicity")
    assets = m.mjcf_model.asset
    assert [t.name for t in assets.find_all("texture")] == list(table["minicity"]["textures"])
    assert [t.name for t in assets.find_all("material")] == list(table["minicity"]["materials"])
    with pytest.raises(KeyError, match="no scene 'moon'"):
        Mjcf("probe").appearance("moon")


def test_a_palette_paints_the_body_unless_told_otherwise(setups) -> None:
    """A slot with colours and no `paint` recolours its prop's first geom (its body); a slot
    without colours recolours nothing; an explicit `paint` is kept."""
    _, camera = setups["lane"]
    slots = camera.scenes[0].slots
    painted = [s for s in slots if len(s.colours) > 1]
    plain = [s for s in slots if len(s.colours) == 1]
    assert painted and plain
    for slot in painted:
        assert slot.paint.tolist() == slot.prop.ids[:1].tolist()
    for slot in plain:
        assert slot.paint.size == 0
    palette = [(0.1, 0.2, 0.3), (0.4, 0.5, 0.6)]
    ids, colours = paint_palette(painted[0].prop, (1,), palette)
    assert ids.tolist() == painted[0].prop.ids[1:2].tolist() and colours.shape == (2, 3)
