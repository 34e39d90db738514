"""The contract every task fulfils; verification, training and the envs only use this.

Conventions
-----------
* State `s` [B, state_dim] in SI units: the dynamics state first, then any constant *context*
  (e.g. a town one-hot) that the dynamics carry through unchanged.
* The controller sees an image [B, 1, H, W] in [-1, 1] and outputs a normalised action
  `a` [B, action_dim] in [-1, 1]; `output_to_action` maps it (affinely) to the physical action the
  dynamics take. `Task.step(s, a)` therefore takes the *controller output*.
* The generator is called as `g(z, condition(s))`, z in the latent box
  [-latent_bound, latent_bound]^latent_dim.
* Safety: `is_safe(s)` per state and `box_is_safe(lo, hi)` per state box (true only if every
  state in the box is safe). `safety_score` / `safety_score_bounds` give the scalar scores
  sigma [B, m] that the safety loss drives towards 0; the task is safe while |sigma_j| < beta_j
  for the path-following tasks (other tasks may have extra constraints checked by `is_safe`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from spvt_rl.dynamics.base import Dynamics

if TYPE_CHECKING:
    from spvt_rl.tasks.render import Camera


class Task(ABC):
    """A benchmark: known dynamics, initial-state distribution, safety spec, reward, expert."""

    name: str
    dynamics: Dynamics
    state_names: tuple[str, ...]
    condition_dim: int
    image_shape: tuple[int, int, int]
    action_dim: int
    latent_dim: int = 10
    latent_bound: float = 1.0
    episode_length: int = 200
    safety_beta: Tensor
    # the controller-output range the actions are defined on (see the conventions above);
    # verification refuses a controller whose output is not bounded to it
    output_range: tuple[float, float] = (-1.0, 1.0)

    # ---- sizes -------------------------------------------------------------------------------
    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    # ---- distributions -----------------------------------------------------------------------
    @abstractmethod
    def sample_initial_states(self, n: int, generator: torch.Generator) -> Tensor:
        """n i.i.d. initial states from the task's distribution D, [n, state_dim]."""

    def sample_data_states(self, n: int, generator: torch.Generator) -> Tensor:
        """States for the image dataset (the data range); the initial distribution by default."""
        return self.sample_initial_states(n, generator)

    def initial_state_bounds(self) -> tuple[Tensor, Tensor] | None:
        """A box [state_dim] x 2 (SI) holding the support of the initial distribution D, or None
        when the task does not know one. User-given initial states outside it are refused: the
        SPV lower bound is a statement about states drawn from D."""
        return None

    def latent_box(
        self, n: int, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32
    ) -> tuple[Tensor, Tensor]:
        """The latent box [-b, b]^latent_dim repeated for n samples."""
        hi = torch.full((n, self.latent_dim), float(self.latent_bound), device=device, dtype=dtype)
        return -hi, hi

    def sample_latent(
        self,
        n: int,
        generator: torch.Generator | None = None,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> Tensor:
        """z ~ U(latent box), [n, latent_dim]."""
        u = torch.rand(n, self.latent_dim, generator=generator, dtype=dtype, device="cpu")
        return ((2.0 * u - 1.0) * self.latent_bound).to(device)

    # ---- generator condition -----------------------------------------------------------------
    @abstractmethod
    def condition(self, s: Tensor) -> Tensor:
        """Generator condition for states s, [B, condition_dim] (differentiable)."""

    @abstractmethod
    def condition_bounds(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        """Sound box on `condition(s)` for s in the state box."""

    # ---- actions and dynamics ----------------------------------------------------------------
    @abstractmethod
    def output_to_action(self, a: Tensor) -> Tensor:
        """Physical action from the controller output a in [-1, 1] (an affine, monotone map)."""

    @abstractmethod
    def action_to_output(self, u: Tensor) -> Tensor:
        """Inverse of `output_to_action`, clipped to [-1, 1] (imitation targets)."""

    def output_bounds_to_action(self, a_lo: Tensor, a_hi: Tensor) -> tuple[Tensor, Tensor]:
        """Box of physical actions for controller outputs in [a_lo, a_hi] (monotone map)."""
        u1, u2 = self.output_to_action(a_lo), self.output_to_action(a_hi)
        return torch.minimum(u1, u2), torch.maximum(u1, u2)

    def step(self, s: Tensor, a: Tensor) -> Tensor:
        """Next full state from state s and controller output a (context passes through)."""
        n = self.dynamics.state_dim
        nxt = self.dynamics.step(s[:, :n], self.output_to_action(a))
        return torch.cat([nxt, s[:, n:]], dim=1)

    def step_bounds(
        self, lo: Tensor, hi: Tensor, a_lo: Tensor, a_hi: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Sound box on `step(s, a)` for s in [lo, hi] and a in [a_lo, a_hi]."""
        n = self.dynamics.state_dim
        u_lo, u_hi = self.output_bounds_to_action(a_lo, a_hi)
        nlo, nhi = self.dynamics.step_bounds(lo[:, :n], hi[:, :n], u_lo, u_hi)
        return torch.cat([nlo, lo[:, n:]], dim=1), torch.cat([nhi, hi[:, n:]], dim=1)

    def step_coupling(self) -> tuple[Tensor, Tensor] | None:
        """Extra rows for a relational step bound (see `spvt_rl.tasks.coupling`):
        (controller-output index [R], condition weights [R, condition_dim]) of the rows
        a[index_r] + W_r . condition that `coupled_step_bounds` takes. None (the default): the
        step uses the action box alone."""
        return None

    def coupled_step_bounds(
        self, lo: Tensor, hi: Tensor, a_lo: Tensor, a_hi: Tensor, y_lo: Tensor, y_hi: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Sound next-state box from the action box and the bounds of the coupling rows."""
        raise NotImplementedError(f"task {self.name!r} has no coupled step bounds")

    # ---- safety and reward -------------------------------------------------------------------
    @abstractmethod
    def is_safe(self, s: Tensor) -> Tensor:
        """Bool [B]: the state satisfies the safety predicate P."""

    @abstractmethod
    def box_is_safe(self, lo: Tensor, hi: Tensor) -> Tensor:
        """Bool [B]: every state in the box satisfies P (sound: never true for an unsafe box)."""

    @abstractmethod
    def safety_score(self, s: Tensor) -> Tensor:
        """Scalar safety scores sigma [B, m] (e.g. cross-track error), 0 is best."""

    @abstractmethod
    def safety_score_bounds(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        """Sound bounds on `safety_score` over a state box, each [B, m]."""

    @abstractmethod
    def reward(self, s: Tensor, a: Tensor, s_next: Tensor) -> Tensor:
        """Per-step reward [B] for taking controller output a in s and landing in s_next."""

    def expert_output(self, s: Tensor) -> Tensor:
        """The expert's controller output in [-1, 1] for state s (imitation target)."""
        raise NotImplementedError(f"task {self.name!r} has no expert controller")

    # ---- units at the edge -------------------------------------------------------------------
    def from_user_units(self, s: Tensor) -> Tensor:
        """States given by a user (files, CLI) -> SI. Identity unless the task says otherwise."""
        return s

    def to_user_units(self, s: Tensor) -> Tensor:
        """SI states -> the task's user-facing units (reports)."""
        return s

    # ---- the true camera h(s, omega) ---------------------------------------------------------
    def make_camera(self, **kwargs) -> Camera:
        """The true camera of this task (MuJoCo stand-in); tasks without one raise."""
        raise NotImplementedError(f"task {self.name!r} has no built-in camera")

    # ---- released models (tasks built on someone else's generator/anchor) --------------------
    def pretrained_generator(self) -> nn.Module | None:
        """A generator that ships with the task (e.g. the authors' CARLA cGAN), else None."""
        return None

    def pretrained_anchor(self) -> nn.Module | None:
        """An anchor controller that ships with the task, else None (it is then pretrained)."""
        return None
