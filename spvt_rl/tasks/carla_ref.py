"""The SPVT authors' CARLA lane-following experiment, rebuilt around their released models.

No renderer: the authors' cGAN generator stands in for the camera and their anchor controller is
the pretrained policy. Conventions (from `../shared/reference/spvt_carla/README.md`):

* state s = (d [m], psi [rad]): cross-track and heading error, SI inside; the authors' files and
  the command line use centimetres and degrees (`from_user_units` / `to_user_units`);
* the generator condition is the state itself (the loader's wrapper rescales to cm/degrees);
* controller output a in [-1, 1] -> steering phi = a * 30 degrees (in radians), applied once;
* dynamics: `PathFollowingBicycle(v = 5 m/s, L = 2.5 m, dt = 0.05 s)`;
* safety: |d| < 0.8 m (a box is safe when both its ends are); score sigma = d, beta = 0.8;
* reward 1 - min(1, |d'| / beta) on the state reached;
* expert: phi_deg = clip(-10 d_m - 3 psi_deg, -30, 30), i.e. the authors'
  clip(-10 (d_cm / 100) - 3 psi_deg);
* initial states: uniform with replacement over the authors' `carla_states.pt`.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
from torch import Tensor, nn

from spvt_rl.dynamics.bicycle import PathFollowingBicycle
from spvt_rl.models import reference
from spvt_rl.tasks.base import Task
from spvt_rl.tasks.coupling import HeadingCoupledStep

_NEEDED = (reference.GENERATOR_FILE, reference.CONTROLLER_FILE, reference.STATES_FILE)


def resolve_reference_dir(reference_dir: str | Path) -> Path:
    """The folder with the authors' three files (relative paths from the current directory)."""
    path = Path(reference_dir).expanduser()
    missing = [name for name in _NEEDED if not (path / name).is_file()]
    if missing:
        raise FileNotFoundError(
            f"task carla_ref: the authors' models are missing from {path.resolve()} "
            f"({', '.join(missing)}); pass task.reference_dir=PATH (or set SPVT_REFERENCE_DIR) "
            f"to the folder holding {', '.join(_NEEDED)}"
        )
    return path


class CarlaReferenceTask(HeadingCoupledStep, Task):
    """CARLA lane following with the authors' generator, anchor and initial states."""

    name = "carla_ref"
    state_names = ("d", "psi")
    condition_dim = 2
    image_shape = reference.REFERENCE_IMAGE_SHAPE
    action_dim = 1
    latent_dim = reference.REFERENCE_LATENT_DIM
    latent_bound = reference.REFERENCE_LATENT_BOUND

    def __init__(
        self,
        reference_dir: str | Path,
        speed: float = 5.0,
        wheelbase: float = 2.5,
        dt: float = 0.05,
        beta: float = 0.8,
        max_steer_deg: float = 30.0,
        episode_length: int = 200,
    ) -> None:
        self.reference_dir = resolve_reference_dir(reference_dir)
        self.dynamics = PathFollowingBicycle(speed=speed, wheelbase=wheelbase, dt=dt)
        self.beta = float(beta)
        self.safety_beta = torch.tensor([self.beta])
        self.max_steer = math.radians(float(max_steer_deg))
        self.episode_length = int(episode_length)
        self._states = reference.load_reference_states(self.reference_dir)  # SI, [N, 2]
        self._user_scale = torch.tensor(reference.SI_TO_REFERENCE_UNITS)

    # ---- distributions -----------------------------------------------------------------------
    @property
    def reference_states(self) -> Tensor:
        """The authors' initial states in SI units, [20000, 2]."""
        return self._states

    def sample_initial_states(self, n: int, generator: torch.Generator) -> Tensor:
        idx = torch.randint(0, self._states.shape[0], (int(n),), generator=generator)
        return self._states[idx].clone()

    def initial_state_bounds(self) -> tuple[Tensor, Tensor]:
        """The bounding box of the authors' states."""
        return self._states.min(dim=0).values, self._states.max(dim=0).values

    # ---- generator condition -----------------------------------------------------------------
    def condition(self, s: Tensor) -> Tensor:
        return s[:, :2]

    def condition_bounds(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        return lo[:, :2], hi[:, :2]

    # ---- actions -----------------------------------------------------------------------------
    def output_to_action(self, a: Tensor) -> Tensor:
        return a * self.max_steer

    def action_to_output(self, u: Tensor) -> Tensor:
        return torch.clamp(u / self.max_steer, -1.0, 1.0)

    def expert_output(self, s: Tensor) -> Tensor:
        d_m, psi_deg = s[:, 0], torch.rad2deg(s[:, 1])
        phi_deg = torch.clamp(-10.0 * d_m - 3.0 * psi_deg, -30.0, 30.0)
        return self.action_to_output(torch.deg2rad(phi_deg)[:, None])

    # ---- safety and reward -------------------------------------------------------------------
    def is_safe(self, s: Tensor) -> Tensor:
        return s[:, 0].abs() < self.beta

    def box_is_safe(self, lo: Tensor, hi: Tensor) -> Tensor:
        return (lo[:, 0] > -self.beta) & (hi[:, 0] < self.beta)

    def safety_score(self, s: Tensor) -> Tensor:
        return s[:, :1]

    def safety_score_bounds(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        return lo[:, :1], hi[:, :1]

    def reward(self, s: Tensor, a: Tensor, s_next: Tensor) -> Tensor:
        return 1.0 - torch.clamp(s_next[:, 0].abs() / self.beta, max=1.0)

    # ---- units -------------------------------------------------------------------------------
    def from_user_units(self, s: Tensor) -> Tensor:
        """(d cm, psi degrees) -> (d m, psi rad)."""
        self._check_user_states(s)
        return s / self._user_scale.to(s.device, s.dtype)

    def to_user_units(self, s: Tensor) -> Tensor:
        """(d m, psi rad) -> (d cm, psi degrees)."""
        self._check_user_states(s)
        return s * self._user_scale.to(s.device, s.dtype)

    def _check_user_states(self, s: Tensor) -> None:
        if s.ndim != 2 or s.shape[1] != 2:
            raise ValueError(f"carla_ref states are [N, 2] (d, psi), got {tuple(s.shape)}")

    # ---- released models ---------------------------------------------------------------------
    def pretrained_generator(self) -> nn.Module:
        return reference.load_reference_generator(self.reference_dir)

    def pretrained_anchor(self) -> nn.Module:
        return reference.load_reference_controller(self.reference_dir)

    def anchor_architecture(self) -> dict:
        """Architecture of the authors' anchor (for bare state dicts such as pid_controller.pth)."""
        return {
            "kind": "mlp_controller",
            "image_shape": list(self.image_shape),
            "action_dim": 1,
            "hidden": [64, 32, 8],
            "batchnorm": True,
        }
