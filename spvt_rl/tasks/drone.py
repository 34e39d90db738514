"""Drone task (AirSim neighbourhood stand-in): a quadrotor hovering in front of an obstacle.

State: the 12-state quadrotor of `spvt_rl.dynamics.quadrotor`, [x, y, z, roll, pitch, yaw,
vx, vy, vz, wx, wy, wz] (world frame, z up, SI units; paper-appendix mass and inertia, dt
0.02 s). Generator condition: (x, y, z, qw, qx, qy, qz), the position and the attitude
quaternion (sound interval bounds through `quaternion_from_euler_bounds`).

Action: controller output a in [-1, 1]^4 -> total thrust F = (a0 + 1) / 2 * f_max
(f_max = 2.5 m g; hover at a0 = -0.2) and body torques tau_i = a_i * max_torque_i.

Initial states: a small box around the hover point (0, 0, 2.5) m, facing the obstacle (+x), the
axis-aligned box `OBSTACLE` = [8, 10] x [-2.5, 2.5] x [0, 6] m. Data states (generator images):
half near the hover point (4x the initial box), half over the whole neighbourhood in front of
and around the obstacle (never inside it), as if flown by hand.

Safe iff 0.2 <= z <= 15 m, |roll| <= 1.2 and |pitch| <= 1.2 rad and the drone (a sphere of
`radius`, conservatively its bounding cube) does not touch the obstacle box.
Safety scores for the SPVT loss: sigma = (z - z_hover, roll, pitch), thresholds
beta = (z_hover - 0.2, 1.2, 1.2): the loss drives the reachable altitude towards the hover height
and the attitude towards level; |sigma_j| < beta_j implies the altitude and attitude parts of the
safety predicate (the obstacle part is checked by `is_safe` / `box_is_safe` only).
Reward (paper appendix): clip(vx, 0, 5) + 1 (alive: the next state is safe) - 0.1 (roll^2 +
pitch^2) - 0.05 |omega|^2. No expert (the paper trains the anchor with PPO); `hover_output` is
a PD hover controller for tests and baselines. Camera: `scenes.neighbourhood`, 64x64 gray.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from spvt_rl.dynamics.quadrotor import STATE_NAMES, Quadrotor
from spvt_rl.dynamics.rotation import quaternion_from_euler, quaternion_from_euler_bounds
from spvt_rl.tasks.base import Task
from spvt_rl.tasks.render import Camera
from spvt_rl.tasks.scenes.neighbourhood import OBSTACLE, NeighbourhoodScene

Z_MIN, Z_MAX, TILT_MAX = 0.2, 15.0, 1.2
# half widths of the initial box around the hover state: position [m], Euler angles [rad],
# velocity [m/s], body rates [rad/s]
INITIAL_HALF_WIDTH = (0.3, 0.3, 0.3) + (0.05,) * 3 + (0.1,) * 3 + (0.05,) * 3


def _vec(values: Sequence[float], n: int, name: str) -> Tensor:
    t = torch.tensor([float(v) for v in values])
    if t.shape != (n,):
        raise ValueError(f"{name} needs {n} numbers, got {list(values)}")
    return t


class DroneTask(Task):
    name = "drone"
    state_names = STATE_NAMES
    condition_dim = 7
    image_shape = (1, 64, 64)
    action_dim = 4

    def __init__(
        self,
        hover: Sequence[float] = (0.0, 0.0, 2.5),
        initial_half_width: Sequence[float] = INITIAL_HALF_WIDTH,
        data_region: Sequence[Sequence[float]] = ((-3.0, 16.0), (-6.0, 6.0), (0.5, 8.0)),
        data_tilt: float = 0.5,
        data_yaw: float = 0.6,
        max_torque: Sequence[float] = (0.05, 0.05, 0.02),
        obstacle: Sequence[Sequence[float]] = OBSTACLE,
        radius: float = 0.25,
        dt: float = 0.02,
        episode_length: int = 200,
        latent_dim: int = 10,
        latent_bound: float = 1.0,
        render_factor: int = 2,
    ) -> None:
        self.dynamics = Quadrotor(dt=dt, max_torque=tuple(float(t) for t in max_torque))
        self.hover = _vec(hover, 3, "hover")
        self.initial_half_width = _vec(initial_half_width, 12, "initial_half_width")
        if bool((self.initial_half_width < 0).any()):
            raise ValueError("initial_half_width must be non-negative")
        self.data_region = torch.tensor([[float(a), float(b)] for a, b in data_region])
        if self.data_region.shape != (3, 2) or bool(
            (self.data_region[:, 0] > self.data_region[:, 1]).any()
        ):
            raise ValueError(f"data_region must be three [low, high] ranges, got {data_region}")
        self.data_tilt = float(data_tilt)
        self.data_yaw = float(data_yaw)
        self.obstacle = tuple(tuple(float(v) for v in c) for c in obstacle)
        lo, hi = (torch.tensor(c) for c in self.obstacle)
        if lo.shape != (3,) or hi.shape != (3,) or bool((lo >= hi).any()):
            raise ValueError(f"obstacle must be (lower corner, upper corner), got {obstacle}")
        self.radius = float(radius)
        self.obstacle_lo, self.obstacle_hi = lo - self.radius, hi + self.radius  # inflated
        z_h = float(self.hover[2])
        if not Z_MIN < z_h < Z_MAX:
            raise ValueError(f"hover altitude {z_h} outside the safe range ({Z_MIN}, {Z_MAX})")
        self.safety_beta = torch.tensor([min(z_h - Z_MIN, Z_MAX - z_h), TILT_MAX, TILT_MAX])
        self.episode_length = int(episode_length)
        self.latent_dim = int(latent_dim)
        self.latent_bound = float(latent_bound)
        self.render_factor = int(render_factor)
        self.action_low = self.dynamics.action_low
        self.action_high = self.dynamics.action_high

    # ---- distributions -----------------------------------------------------------------------
    def _centre(self) -> Tensor:
        c = torch.zeros(12)
        c[:3] = self.hover
        return c

    def sample_initial_states(self, n: int, generator: torch.Generator) -> Tensor:
        u = 2.0 * torch.rand(n, 12, generator=generator) - 1.0
        return self._centre() + u * self.initial_half_width

    def initial_state_bounds(self) -> tuple[Tensor, Tensor]:
        """The initial box around the hover state."""
        return self._centre() - self.initial_half_width, self._centre() + self.initial_half_width

    def sample_data_states(self, n: int, generator: torch.Generator) -> Tensor:
        near = n // 2
        u = 2.0 * torch.rand(near, 12, generator=generator) - 1.0
        states = [self._centre() + u * (4.0 * self.initial_half_width)]
        wide = n - near
        while wide > 0:  # rejection: never inside (or touching) the obstacle
            m = 2 * wide + 8
            pos = self.data_region[:, 0] + (self.data_region[:, 1] - self.data_region[:, 0]) * (
                torch.rand(m, 3, generator=generator)
            )
            inside = ((pos > self.obstacle_lo - 0.3) & (pos < self.obstacle_hi + 0.3)).all(dim=1)
            pos = pos[~inside][:wide]
            k = pos.shape[0]
            euler = (2.0 * torch.rand(k, 3, generator=generator) - 1.0) * torch.tensor(
                [self.data_tilt, self.data_tilt, self.data_yaw]
            )
            rates = (2.0 * torch.rand(k, 6, generator=generator) - 1.0) * torch.tensor(
                [1.0, 1.0, 1.0, 0.5, 0.5, 0.5]
            )
            states.append(torch.cat([pos, euler, rates], dim=1))
            wide -= k
        out = torch.cat(states)
        return out[torch.randperm(n, generator=generator)]

    # ---- generator condition -----------------------------------------------------------------
    def condition(self, s: Tensor) -> Tensor:
        return torch.cat([s[:, 0:3], quaternion_from_euler(s[:, 3:6])], dim=1)

    def condition_bounds(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        q_lo, q_hi = quaternion_from_euler_bounds(lo[:, 3:6], hi[:, 3:6])
        return torch.cat([lo[:, 0:3], q_lo], dim=1), torch.cat([hi[:, 0:3], q_hi], dim=1)

    # ---- actions -----------------------------------------------------------------------------
    def output_to_action(self, a: Tensor) -> Tensor:
        low = self.action_low.to(a.device, a.dtype)
        high = self.action_high.to(a.device, a.dtype)
        return low + (a + 1.0) * 0.5 * (high - low)

    def action_to_output(self, u: Tensor) -> Tensor:
        low = self.action_low.to(u.device, u.dtype)
        high = self.action_high.to(u.device, u.dtype)
        return (2.0 * (u - low) / (high - low) - 1.0).clamp(-1.0, 1.0)

    # ---- safety and reward -------------------------------------------------------------------
    def _collides(self, pos: Tensor) -> Tensor:
        lo, hi = self.obstacle_lo.to(pos), self.obstacle_hi.to(pos)
        return ((pos >= lo) & (pos <= hi)).all(dim=1)

    def is_safe(self, s: Tensor) -> Tensor:
        z, roll, pitch = s[:, 2], s[:, 3], s[:, 4]
        ok = (z >= Z_MIN) & (z <= Z_MAX) & (roll.abs() <= TILT_MAX) & (pitch.abs() <= TILT_MAX)
        return ok & ~self._collides(s[:, 0:3]) & ~s.isnan().any(dim=1)

    def box_is_safe(self, lo: Tensor, hi: Tensor) -> Tensor:
        ok = (lo[:, 2] >= Z_MIN) & (hi[:, 2] <= Z_MAX)
        for j in (3, 4):
            ok = ok & (lo[:, j] >= -TILT_MAX) & (hi[:, j] <= TILT_MAX)
        o_lo, o_hi = self.obstacle_lo.to(lo), self.obstacle_hi.to(lo)
        apart = ((hi[:, 0:3] < o_lo) | (lo[:, 0:3] > o_hi)).any(dim=1)  # separated on some axis
        no_nan = ~(lo.isnan().any(dim=1) | hi.isnan().any(dim=1))
        return ok & apart & no_nan

    def safety_score(self, s: Tensor) -> Tensor:
        return torch.stack([s[:, 2] - float(self.hover[2]), s[:, 3], s[:, 4]], dim=1)

    def safety_score_bounds(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        return self.safety_score(lo), self.safety_score(hi)

    def reward(self, s: Tensor, a: Tensor, s_next: Tensor) -> Tensor:
        forward = s_next[:, 6].clamp(0.0, 5.0)
        alive = self.is_safe(s_next).to(s_next.dtype)
        attitude = -0.1 * (s_next[:, 3] ** 2 + s_next[:, 4] ** 2)
        angular = -0.05 * (s_next[:, 9:12] ** 2).sum(dim=1)
        return forward + alive + attitude + angular

    def hover_output(self, s: Tensor) -> Tensor:
        """A PD controller holding the hover point level (not the paper's anchor; for tests)."""
        d = self.dynamics
        err = self.hover.to(s) - s[:, 0:3]
        vel, euler, rates = s[:, 6:9], s[:, 3:6], s[:, 9:12]
        # desired tilt from the horizontal position error (pitch > 0 accelerates along +x,
        # roll > 0 along -y at zero yaw), limited to 0.3 rad
        pitch_des = (0.3 * err[:, 0] - 0.5 * vel[:, 0]).clamp(-0.3, 0.3)
        roll_des = -(0.3 * err[:, 1] - 0.5 * vel[:, 1]).clamp(-0.3, 0.3)
        tilt = torch.cos(euler[:, 0]) * torch.cos(euler[:, 1])
        thrust = d.mass * (d.gravity + 2.0 * err[:, 2] - 2.0 * vel[:, 2]) / tilt.clamp(min=0.5)
        target = torch.stack([roll_des, pitch_des, torch.zeros_like(roll_des)], dim=1)
        inertia = torch.tensor(d.inertia).to(s)
        tau = inertia * (25.0 * (target - euler) - 10.0 * rates)
        return self.action_to_output(torch.cat([thrust.unsqueeze(1), tau], dim=1))

    # ---- the camera --------------------------------------------------------------------------
    def make_camera(self, **kwargs) -> Camera:
        options = {"factor": self.render_factor}
        options.update(kwargs)
        return Camera([NeighbourhoodScene(self.obstacle)], self.image_shape, **options)
