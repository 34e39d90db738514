"""Image-based controllers pi(image) -> normalised action in [-1, 1]."""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn


class MLPController(nn.Module):
    """Flatten -> [Linear (BatchNorm1d) ReLU]* -> Linear -> Tanh.

    With `batchnorm=True` and hidden (64, 32, 8) on an 8x16 image this is exactly the layout of
    the authors' CARLA anchor (keys `network.0` ... `network.9`). Bounds use eval mode.
    """

    def __init__(
        self,
        image_shape: Sequence[int],
        action_dim: int,
        hidden: Sequence[int] = (128, 64, 32, 8),
        batchnorm: bool = False,
    ) -> None:
        super().__init__()
        self.image_shape = tuple(int(x) for x in image_shape)
        self.action_dim = int(action_dim)
        width = 1
        for x in self.image_shape:
            width *= x
        layers: list[nn.Module] = []
        for h in hidden:
            layers.append(nn.Linear(width, int(h)))
            if batchnorm:
                layers.append(nn.BatchNorm1d(int(h)))
            layers.append(nn.ReLU())
            width = int(h)
        layers += [nn.Linear(width, self.action_dim), nn.Tanh()]
        self.network = nn.Sequential(*layers)

    def forward(self, image: Tensor) -> Tensor:
        return self.network(image.flatten(1))
