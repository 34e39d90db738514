"""The four stand-in tasks on the Task contract: sound boxes, safety, experts, configs."""

from __future__ import annotations

import math

import pytest
import torch

from spvt_rl.config import compose
from spvt_rl.dynamics.rotation import quaternion_from_euler
from spvt_rl.tasks import make_task
from spvt_rl.tasks.drone import DroneTask
from spvt_rl.tasks.lane import LaneTask
from spvt_rl.tasks.minicity import MiniCityTask
from spvt_rl.tasks.taxi import TaxiTask

NAMES = ("taxi", "lane", "minicity", "drone")


@pytest.fixture(scope="module", params=NAMES)
def task(request):
    return make_task(compose([f"task={request.param}"]).task)


def _boxes(task, n, seed, width_frac=0.05):
    """Random state boxes inside (a widening of) the data range, context kept exact."""
    g = torch.Generator().manual_seed(seed)
    centre = task.sample_data_states(n, g).double()
    spread = centre.abs().amax(0).clamp(min=0.1)
    width = width_frac * spread * torch.rand(n, task.state_dim, generator=g, dtype=torch.float64)
    if isinstance(task, LaneTask):
        width[:, 2:] = 0.0
    return centre - width, centre + width


def _inside(lo, hi, m, seed):
    g = torch.Generator().manual_seed(seed)
    t = torch.rand(m, *lo.shape, generator=g, dtype=lo.dtype)
    t[0], t[1] = 0.0, 1.0  # the two extreme corners
    return torch.minimum(torch.maximum(lo + t * (hi - lo), lo), hi)


# ---- soundness of the box maps --------------------------------------------------------------
def test_step_bounds_contain_sampled_steps(task):
    lo, hi = _boxes(task, 64, seed=1)
    g = torch.Generator().manual_seed(2)
    a = 2 * torch.rand(64, task.action_dim, generator=g, dtype=torch.float64) - 1
    a_w = 0.2 * torch.rand(64, task.action_dim, generator=g, dtype=torch.float64)
    a_lo, a_hi = (a - a_w).clamp(-1, 1), (a + a_w).clamp(-1, 1)
    n_lo, n_hi = task.step_bounds(lo, hi, a_lo, a_hi)
    s = _inside(lo, hi, 200, 3).flatten(0, 1)
    u = _inside(a_lo, a_hi, 200, 4).flatten(0, 1)
    nxt = task.step(s, u).view(200, 64, -1)
    assert ((nxt >= n_lo) & (nxt <= n_hi)).all()
    # the context (lane town) passes through exactly
    if isinstance(task, LaneTask):
        assert torch.equal(n_lo[:, 2:], lo[:, 2:]) and torch.equal(n_hi[:, 2:], hi[:, 2:])


def test_condition_and_score_bounds_contain_samples(task):
    lo, hi = _boxes(task, 64, seed=5, width_frac=0.3)
    c_lo, c_hi = task.condition_bounds(lo, hi)
    z_lo, z_hi = task.safety_score_bounds(lo, hi)
    s = _inside(lo, hi, 300, 6).flatten(0, 1)
    c = task.condition(s).view(300, 64, -1)
    z = task.safety_score(s).view(300, 64, -1)
    assert c.shape[-1] == task.condition_dim and z.shape[-1] == len(task.safety_beta)
    assert ((c >= c_lo) & (c <= c_hi)).all()
    assert ((z >= z_lo) & (z <= z_hi)).all()


def test_box_is_safe_is_sound_and_not_vacuous(task):
    g = torch.Generator().manual_seed(7)
    lo, hi = _boxes(task, 400, seed=8, width_frac=0.6)
    if isinstance(task, DroneTask):  # push some boxes towards the obstacle and the limits
        centre = task.sample_data_states(400, g).double()
        centre[:100, 0:3] = torch.tensor([7.6, 0.0, 3.0], dtype=torch.float64)
        centre[100:150, 2] = 0.3
        centre[150:200, 3] = 1.15
        half = 0.5 * torch.rand(400, 12, generator=g, dtype=torch.float64)
        lo, hi = centre - half, centre + half
    safe_box = task.box_is_safe(lo, hi)
    s = _inside(lo, hi, 400, 9)
    safe_pts = task.is_safe(s.flatten(0, 1)).view(400, -1)
    assert safe_pts[:, safe_box].all(), "a box reported safe contains an unsafe sample"
    assert safe_box.any() and (~safe_box).any()
    # every unsafe sample lies in a box reported unsafe, and scores respect beta when safe
    beta = task.safety_beta.double()
    sigma = task.safety_score(s.flatten(0, 1))
    inside = (sigma.abs() < beta).all(dim=1)
    if not isinstance(task, DroneTask):  # path following: safe <=> |d| < beta
        assert torch.equal(inside, task.is_safe(s.flatten(0, 1)))


def test_nan_states_are_unsafe(task):
    s = task.sample_initial_states(2, torch.Generator().manual_seed(0)).double()
    s[0, 0] = float("nan")
    s[1, 1] = float("nan")  # NaN anywhere makes a state (and a box) unsafe
    assert not task.is_safe(s).any()
    assert not task.box_is_safe(s, s).any()


# ---- actions, distributions, reward --------------------------------------------------------------
def test_action_maps_are_affine_inverses(task):
    a = torch.linspace(-1, 1, 21).unsqueeze(1).repeat(1, task.action_dim).double()
    u = task.output_to_action(a)
    assert torch.allclose(task.action_to_output(u), a, atol=1e-12)
    assert torch.equal(task.action_to_output(u * 10), task.action_to_output(u * 10).clamp(-1, 1))
    lo, hi = task.output_bounds_to_action(a[:10], a[11:])
    assert (lo <= hi).all()


def test_initial_states_are_in_range_and_safe(task):
    g = torch.Generator().manual_seed(3)
    s = task.sample_initial_states(2000, g)
    assert s.shape == (2000, task.state_dim)
    assert task.is_safe(s).all()
    assert torch.equal(s, task.sample_initial_states(2000, torch.Generator().manual_seed(3)))
    if not isinstance(task, DroneTask):
        assert s[:, 0].min() >= task.d_range[0] and s[:, 0].max() <= task.d_range[1]
        assert s[:, 1].min() >= task.psi_range[0] and s[:, 1].max() <= task.psi_range[1]
        assert s[:, 0].std() > 0.25 * (task.d_range[1] - task.d_range[0]) / math.sqrt(12) * 3


def test_path_reward_and_score():
    task = LaneTask()
    s = torch.tensor([[0.0, 0.0, 1, 0, 0, 0], [0.5, 0.1, 0, 1, 0, 0], [-1.5, 0.0, 0, 0, 0, 1]])
    r = task.reward(s, torch.zeros(3, 1), s)
    assert torch.allclose(r, torch.tensor([1.0, 0.5, 0.0]))
    assert torch.equal(task.safety_score(s), s[:, :1])
    assert task.is_safe(s).tolist() == [True, True, False]


@pytest.mark.parametrize("cls", [TaxiTask, LaneTask, MiniCityTask])
def test_expert_keeps_the_lane_from_the_whole_initial_range(cls):
    """Closed loop with the true dynamics from sampled states and the range's corners."""
    task = cls()
    s = task.sample_initial_states(3000, torch.Generator().manual_seed(11))
    corners = torch.tensor([[d, p] for d in task.d_range for p in task.psi_range], dtype=s.dtype)
    s[:4, :2] = corners
    worst = s[:, 0].abs()
    for _ in range(task.episode_length):
        s = task.step(s, task.expert_output(s))
        worst = torch.maximum(worst, s[:, 0].abs())
        assert task.is_safe(s).all()
    assert worst.max() < task.beta
    assert s[:, 0].abs().max() < 0.5 * task.beta, "the expert should also bring d back"


def test_taxinet_law_in_degrees():
    task = TaxiTask()
    s = torch.tensor([[2.0, math.radians(3.0)]])
    phi_deg = math.degrees(task.expert_steering(s).item())
    assert phi_deg == pytest.approx(-0.74 * 2.0 - 0.44 * 3.0, rel=1e-6)


def test_lane_context_is_one_hot_and_checked():
    task = LaneTask(towns=[2, 4])
    s = task.sample_initial_states(500, torch.Generator().manual_seed(0))
    ctx = s[:, 2:]
    assert torch.equal(ctx.sum(1), torch.ones(500))
    assert set(task.town_index(s).tolist()) == {1, 3}
    bad = s[:2].clone()
    bad[0, 2:] = torch.tensor([0.5, 0.5, 0, 0])
    with pytest.raises(ValueError, match="one-hot"):
        task.town_index(bad)
    with pytest.raises(ValueError, match="towns"):
        LaneTask(towns=[0, 5])


def test_minicity_condition_pad_matches_lane():
    task = MiniCityTask(condition_pad=4)
    s = task.sample_initial_states(5, torch.Generator().manual_seed(0))
    c = task.condition(s)
    assert c.shape == (5, LaneTask().condition_dim)
    assert torch.equal(c[:, :2], s) and not c[:, 2:].any()
    lo, hi = task.condition_bounds(s - 0.1, s + 0.1)
    assert lo.shape == hi.shape == (5, 6)


def test_drone_condition_quaternion_and_action():
    task = DroneTask()
    s = task.sample_data_states(300, torch.Generator().manual_seed(1))
    c = task.condition(s)
    assert torch.equal(c[:, :3], s[:, :3])
    assert torch.allclose(c[:, 3:], quaternion_from_euler(s[:, 3:6]))
    assert torch.allclose(c[:, 3:].norm(dim=1), torch.ones(300), atol=1e-6)
    hover = task.output_to_action(torch.tensor([[-0.2, 0.0, 0.0, 0.0]]))
    assert hover[0, 0].item() == pytest.approx(task.dynamics.hover_thrust, rel=1e-5)
    full = task.output_to_action(torch.ones(1, 4))
    assert torch.allclose(full[0], torch.tensor([task.dynamics.f_max, 0.05, 0.05, 0.02]))


def test_drone_data_states_avoid_the_obstacle_and_cover_it():
    task = DroneTask()
    s = task.sample_data_states(4000, torch.Generator().manual_seed(2))
    assert task.is_safe(s).all()
    lo, hi = task.obstacle_lo, task.obstacle_hi
    assert ((s[:, 0] > hi[0]) & (s[:, 2] > hi[2])).any(), "no data states above/behind it"
    assert (s[:, 0] < lo[0]).float().mean() > 0.5


def test_drone_safety_and_reward():
    task = DroneTask()
    base = torch.zeros(1, 12)
    base[0, 2] = 2.5
    cases = {
        "hover": (base.clone(), True),
        "low": (base.clone().index_fill_(1, torch.tensor([2]), 0.1), False),
        "high": (base.clone().index_fill_(1, torch.tensor([2]), 15.5), False),
        "tilted": (base.clone().index_fill_(1, torch.tensor([4]), 1.3), False),
        "obstacle": (torch.tensor([[9.0, 0.0, 3.0] + [0.0] * 9]), False),
        "touching": (torch.tensor([[7.8, 0.0, 3.0] + [0.0] * 9]), False),  # radius 0.25
        "above it": (torch.tensor([[9.0, 0.0, 6.5] + [0.0] * 9]), True),
    }
    for name, (s, safe) in cases.items():
        assert bool(task.is_safe(s)) == safe, name
    s = base.clone()
    s[0, 6] = 7.0  # fast forward: reward clips at 5
    s[0, 9] = 1.0
    r = task.reward(s, torch.zeros(1, 4), s)
    assert r.item() == pytest.approx(5.0 + 1.0 - 0.05)
    assert torch.allclose(task.safety_beta, torch.tensor([2.3, 1.2, 1.2]))


def test_drone_hover_controller_stays_alive():
    task = DroneTask()
    s = task.sample_initial_states(500, torch.Generator().manual_seed(4))
    for _ in range(task.episode_length):
        s = task.step(s, task.hover_output(s))
        assert task.is_safe(s).all()
    assert (s[:, :3] - task.hover).abs().max() < 0.2


def test_configs_build_the_tasks():
    for name, cls in zip(NAMES, (TaxiTask, LaneTask, MiniCityTask, DroneTask)):
        cfg = compose([f"task={name}", "preset=smoke"])
        task = make_task(cfg.task)
        assert isinstance(task, cls) and task.name == name
        assert int(cfg.data.n) == 64
    assert int(compose(["task=minicity"]).data.n) == 400
    assert int(compose(["task=taxi"]).data.n) == 20000
    assert compose(["task=drone"]).generator.kind != compose(["task=taxi"]).generator.kind
    with pytest.raises(TypeError):
        make_task({"name": "lane", "params": {"no_such_option": 1}})
