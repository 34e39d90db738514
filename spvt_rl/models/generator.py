"""Conditional generators g(z, condition) -> image [B, 1, H, W] in [-1, 1]."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn


def condition_scale_tensor(scale: Sequence[float] | None, condition_dim: int) -> Tensor:
    """The per-feature condition factor as a tensor (ones when None), checked for its length."""
    out = torch.ones(condition_dim) if scale is None else torch.tensor([float(x) for x in scale])
    if out.shape != (condition_dim,):
        raise ValueError(f"condition_scale has {out.numel()} entries, expected {condition_dim}")
    return out


def generator_io(
    latent_dim: int, condition_dim: int, image_shape: Sequence[int]
) -> tuple[int, int, tuple[int, ...]]:
    """A generator's (latent_dim, condition_dim, image_shape) as the ints its attributes hold."""
    return int(latent_dim), int(condition_dim), tuple(int(x) for x in image_shape)


class MLPGenerator(nn.Module):
    """MLP cGAN generator: cat(z, condition * condition_scale) -> ReLU MLP -> Tanh -> image.

    `condition_scale` (a constant per-feature factor, default 1) lets a model trained in other
    units (e.g. the authors' centimetres and degrees) take SI conditions; the bound engine sees
    it as a multiplication by a constant. Layers live in `self.model` (keys `model.0`, ...).
    """

    def __init__(
        self,
        latent_dim: int,
        condition_dim: int,
        image_shape: Sequence[int],
        hidden: Sequence[int] = (256, 256, 256, 256),
        condition_scale: Sequence[float] | None = None,
    ) -> None:
        super().__init__()
        self.latent_dim, self.condition_dim, self.image_shape = generator_io(
            latent_dim, condition_dim, image_shape
        )
        out_dim = 1
        for x in self.image_shape:
            out_dim *= x
        layers: list[nn.Module] = []
        width = self.latent_dim + self.condition_dim
        for h in hidden:
            layers += [nn.Linear(width, int(h)), nn.ReLU()]
            width = int(h)
        layers += [nn.Linear(width, out_dim), nn.Tanh()]
        self.model = nn.Sequential(*layers)
        self.register_buffer(
            "condition_scale", condition_scale_tensor(condition_scale, condition_dim)
        )

    def forward(self, z: Tensor, condition: Tensor) -> Tensor:
        x = torch.cat([z, condition * self.condition_scale], dim=1)
        return self.model(x).view(-1, *self.image_shape)


class AdditiveLatentGenerator(nn.Module):
    """Verification-friendly cGAN generator: g(z, s) = tanh(MLP(s)) + W z.

    The state decides the scene through a ReLU MLP with a Tanh output; the latent (the
    perceptual environment's variation) enters *affinely*, through one linear map W shared by
    all states. For a fixed state the image is then exactly affine in z, so a linear bound
    (CROWN) on controller(g(s, z)) keeps the whole dependence on z through the generator
    without any relaxation, and the controller's first layer sees W1 W z exactly: a controller
    that is insensitive to the nuisance directions (W1 W small) gets a tight certificate. The
    price is expressiveness: z can only add a state-independent pattern (brightness, haze and
    texture shifts). Layers: `scene` (the state MLP) and `latent` (W, no bias).

    `scene_activation="none"` drops the scene's output Tanh (images are then not clipped to
    [-1, 1], the data keeps them close): generator + MLP controller is then a pure ReLU chain
    in real arithmetic, which the bound engine's fast dense-chain pass can take.
    """

    def __init__(
        self,
        latent_dim: int,
        condition_dim: int,
        image_shape: Sequence[int],
        hidden: Sequence[int] = (256, 256),
        condition_scale: Sequence[float] | None = None,
        scene_activation: str = "tanh",
    ) -> None:
        super().__init__()
        if scene_activation not in ("tanh", "none"):
            raise ValueError(f"scene_activation must be 'tanh' or 'none', got {scene_activation!r}")
        self.latent_dim, self.condition_dim, self.image_shape = generator_io(
            latent_dim, condition_dim, image_shape
        )
        self.scene_activation = scene_activation
        out_dim = 1
        for x in self.image_shape:
            out_dim *= x
        layers: list[nn.Module] = []
        width = self.condition_dim
        for h in hidden:
            layers += [nn.Linear(width, int(h)), nn.ReLU()]
            width = int(h)
        layers.append(nn.Linear(width, out_dim))
        if scene_activation == "tanh":
            layers.append(nn.Tanh())
        self.scene = nn.Sequential(*layers)
        self.latent = nn.Linear(self.latent_dim, out_dim, bias=False)
        self.register_buffer(
            "condition_scale", condition_scale_tensor(condition_scale, condition_dim)
        )

    def forward(self, z: Tensor, condition: Tensor) -> Tensor:
        image = self.scene(condition * self.condition_scale) + self.latent(z)
        return image.view(-1, *self.image_shape)
