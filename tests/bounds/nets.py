"""Small random networks covering every op family the bound engine supports, and samplers.

Each builder takes a `torch.Generator` so hypothesis can drive the weights through a seed.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

FAMILIES = (
    "relu_mlp",
    "leaky_mlp",
    "tanh_mlp",
    "sigmoid_mlp",
    "batchnorm_mlp",
    "functional",
    "two_input",
    "conv",
    "conv_transpose",
    "residual",
)


def _randomize(module: nn.Module, gen: torch.Generator, scale: float = 1.5) -> nn.Module:
    """Random weights (a bit larger than default init, so activations cross zero) and stats."""
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, (nn.Linear, nn.Conv2d, nn.ConvTranspose2d)):
                fan_in = m.weight[0].numel() if not isinstance(m, nn.ConvTranspose2d) else (
                    m.weight.shape[0] * m.weight.shape[2] * m.weight.shape[3] // max(m.stride[0] * m.stride[1], 1)
                )  # fmt: skip
                m.weight.copy_(torch.randn(m.weight.shape, generator=gen) * scale / fan_in**0.5)
                if m.bias is not None:
                    m.bias.copy_(torch.randn(m.bias.shape, generator=gen) * 0.5)
            elif isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)):
                n = m.num_features
                m.running_mean.copy_(torch.randn(n, generator=gen) * 0.3)
                m.running_var.copy_(torch.rand(n, generator=gen) + 0.5)
                m.weight.copy_(torch.randn(n, generator=gen))
                m.bias.copy_(torch.randn(n, generator=gen) * 0.3)
    return module.eval()


def mlp(dims: list[int], act: type[nn.Module] = nn.ReLU, batchnorm: bool = False) -> nn.Module:
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            if batchnorm:
                layers.append(nn.BatchNorm1d(dims[i + 1]))
            layers.append(act())
    return nn.Sequential(*layers)


class Functional(nn.Module):
    """Functional forms, constant buffers, scalar arithmetic and reshapes in one forward."""

    def __init__(self, d_in: int, hidden: int) -> None:
        super().__init__()
        self.a = nn.Linear(d_in, hidden)
        self.b = nn.Linear(hidden, 6)
        self.register_buffer("gain", torch.linspace(0.5, 2.0, hidden))
        self.drop = nn.Dropout(0.3)

    def forward(self, x: Tensor) -> Tensor:
        h = F.relu(self.a(x) * self.gain - 0.25)
        h = torch.tanh(self.drop(h) / 1.5)
        h = F.leaky_relu(h.unsqueeze(1), 0.1).view(x.shape[0], -1)
        y = -self.b(h) + 1.0
        return torch.sigmoid(2.0 * y.reshape(-1, 2, 3)).flatten(1)


class TwoInput(nn.Module):
    """forward(z, s) = head(cat([z, s * scale])), like the project's conditional generator."""

    def __init__(self, dz: int, ds: int, hidden: int) -> None:
        super().__init__()
        self.register_buffer("scale", torch.linspace(3.0, 0.5, ds))
        self.net = nn.Sequential(
            nn.Linear(dz + ds, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.Tanh(),
            nn.Linear(hidden, 3),
        )  # fmt: skip

    def forward(self, z: Tensor, s: Tensor) -> Tensor:
        return self.net(torch.cat([z, s * self.scale], dim=1))


class ConvNet(nn.Module):
    def __init__(self, c: int = 2, hw: int = 6) -> None:
        super().__init__()
        self.hw = hw
        self.body = nn.Sequential(
            nn.Conv2d(1, c, 3, padding=1), nn.BatchNorm2d(c), nn.ReLU(),
            nn.Conv2d(c, c, 3, stride=2, padding=1, bias=False), nn.Sigmoid(),
            nn.Flatten(), nn.Linear(c * ((hw + 1) // 2) ** 2, 3),
        )  # fmt: skip

    def forward(self, x: Tensor) -> Tensor:
        return self.body(x.view(-1, 1, self.hw, self.hw))


class ConvTransposeNet(nn.Module):
    def __init__(self, d_in: int = 4, c: int = 3) -> None:
        super().__init__()
        self.c = c
        self.proj = nn.Linear(d_in, c * 4)
        self.up = nn.Sequential(
            nn.LeakyReLU(0.2),
            nn.ConvTranspose2d(c, c, 4, stride=2, padding=1), nn.BatchNorm2d(c), nn.ReLU(),
            nn.ConvTranspose2d(c, 1, 3, stride=2, padding=1, output_padding=1), nn.Tanh(),
        )  # fmt: skip

    def forward(self, x: Tensor) -> Tensor:
        return self.up(self.proj(x).view(-1, self.c, 2, 2)).flatten(1)


class Residual(nn.Module):
    """x + conv(relu(bn(conv(x)))) twice, then a dense head."""

    def __init__(self, c: int = 2, hw: int = 4) -> None:
        super().__init__()
        self.c, self.hw = c, hw
        self.inp = nn.Linear(3, c * hw * hw)
        self.blocks = nn.ModuleList(
            nn.Sequential(
                nn.Conv2d(c, c, 3, padding=1),
                nn.BatchNorm2d(c),
                nn.ReLU(),
                nn.Conv2d(c, c, 3, padding=1),
            )
            for _ in range(2)
        )
        self.head = nn.Linear(c * hw * hw, 2)

    def forward(self, x: Tensor) -> Tensor:
        h = self.inp(x).view(-1, self.c, self.hw, self.hw)
        for block in self.blocks:
            h = h + block(h)
        return torch.tanh(self.head(torch.relu(h).flatten(1)))


def build(family: str, gen: torch.Generator) -> tuple[nn.Module, list[tuple[int, ...]]]:
    """A random network of `family` and the per-sample shapes of its inputs."""
    if family == "relu_mlp":
        net, shapes = mlp([3, 8, 8, 2]), [(3,)]
    elif family == "leaky_mlp":
        net, shapes = mlp([3, 7, 6, 2], act=lambda: nn.LeakyReLU(0.15)), [(3,)]
    elif family == "tanh_mlp":
        net, shapes = mlp([2, 6, 6, 2], act=nn.Tanh), [(2,)]
    elif family == "sigmoid_mlp":
        net, shapes = mlp([2, 6, 5, 1], act=nn.Sigmoid), [(2,)]
    elif family == "batchnorm_mlp":
        net, shapes = mlp([4, 8, 6, 2], batchnorm=True), [(4,)]
    elif family == "functional":
        net, shapes = Functional(3, 6), [(3,)]
    elif family == "two_input":
        net, shapes = TwoInput(3, 2, 6), [(3,), (2,)]
    elif family == "conv":
        net, shapes = ConvNet(), [(36,)]
    elif family == "conv_transpose":
        net, shapes = ConvTransposeNet(), [(4,)]
    elif family == "residual":
        net, shapes = Residual(), [(3,)]
    else:
        raise KeyError(family)
    return _randomize(net, gen).double(), shapes


def random_boxes(
    shapes: list[tuple[int, ...]], batch: int, gen: torch.Generator, max_radius: float = 1.0
) -> tuple[list[Tensor], list[Tensor]]:
    """Boxes with random centres and radii; some coordinates have zero width."""
    lows, highs = [], []
    for shape in shapes:
        c = torch.randn(batch, *shape, generator=gen, dtype=torch.float64)
        r = torch.rand(batch, *shape, generator=gen, dtype=torch.float64) * max_radius
        r = r * (torch.rand(batch, *shape, generator=gen, dtype=torch.float64) > 0.15)
        lows.append(c - r)
        highs.append(c + r)
    return lows, highs


def sample_box(
    lows: list[Tensor], highs: list[Tensor], n: int, gen: torch.Generator
) -> list[Tensor]:
    """`n` points per box: all-low and all-high corners, random corners, uniform points.

    Returns tensors [batch * n, ...] ordered sample-major (point j of box b at b * n + j).
    """
    points = []
    for lo, hi in zip(lows, highs):
        b = lo.shape[0]
        u = torch.rand(b, n, *lo.shape[1:], generator=gen, dtype=lo.dtype)
        corners = n // 3
        u[:, :corners] = u[:, :corners].round()
        u[:, 0] = 0.0
        u[:, 1] = 1.0
        x = lo.unsqueeze(1) + u * (hi - lo).unsqueeze(1)
        points.append(x.reshape(b * n, *lo.shape[1:]))
    return points


def assert_contains(
    module: nn.Module,
    lows: list[Tensor],
    highs: list[Tensor],
    lb: Tensor,
    ub: Tensor,
    n: int,
    gen: torch.Generator,
    tol: float = 1e-9,
) -> None:
    """Every sampled output lies in [lb, ub] (up to `tol` times the output scale)."""
    points = sample_box(lows, highs, n, gen)
    with torch.no_grad():
        y = module(*points).reshape(lb.shape[0], n, *lb.shape[1:])
    lb, ub = lb.detach(), ub.detach()
    scale = 1.0 + float(y.abs().amax())
    low_gap = float((lb.unsqueeze(1) - y).amax())
    high_gap = float((y - ub.unsqueeze(1)).amax())
    assert low_gap <= tol * scale, f"output below the lower bound by {low_gap:.3g}"
    assert high_gap <= tol * scale, f"output above the upper bound by {high_gap:.3g}"
