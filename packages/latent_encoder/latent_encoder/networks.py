"""Encoder q(s | o) and decoder p(o | s) of DLGPD (paper appendix D), plus lighter configs.

Shapes: observations ``B x 6 x R x R`` floats in [0, 1] (two stacked RGB frames at resolution R),
latents ``B x D``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F


@dataclass(frozen=True)
class NetworkConfig:
    """Architecture of encoder and decoder.

    ``paper``: 64x64 input, conv 32-64-128-256 (4x4, stride 2), linear 1024 -> D heads, decoder
    mirrored (PlaNet-style). ``fast``: 32x32 input (frames area-downsampled), conv 16-32-64 and
    a mirrored decoder: ~0.19 s per batch-1024 training step on 2 cores versus ~4.2 s.
    """

    name: str = "fast"
    resolution: int = 32
    channels: tuple[int, ...] = (16, 32, 64)
    latent_dim: int = 3
    decoder_channels: tuple[int, ...] = (64, 32, 16)

    def __post_init__(self) -> None:
        if self.resolution not in (16, 32, 64, 128):
            raise ValueError(f"resolution must be 16, 32, 64 or 128, got {self.resolution}")
        if self.latent_dim < 1:
            raise ValueError(f"latent_dim must be >= 1, got {self.latent_dim}")
        if len(self.channels) < 2 or self.resolution >> len(self.channels) < 2:
            raise ValueError(
                f"{len(self.channels)} stride-2 layers do not fit resolution {self.resolution}"
            )

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> NetworkConfig:
        d = dict(d)
        for key in ("channels", "decoder_channels"):
            d[key] = tuple(d[key])
        return cls(**d)


PAPER = NetworkConfig("paper", 64, (32, 64, 128, 256), 3, (128, 64, 32, 6))
FAST = NetworkConfig("fast", 32, (16, 32, 64), 3, (64, 32, 16))
CONFIGS = {"paper": PAPER, "fast": FAST}


def _conv_out(resolution: int, layers: int, kernel: int = 4, stride: int = 2) -> int:
    size = resolution
    for _ in range(layers):
        size = (size - kernel) // stride + 1
    return size


STD_OFFSET = 0.55  # sigma = softplus(std head + STD_OFFSET) + STD_FLOOR (paper)
STD_FLOOR = 0.01


class Encoder(nn.Module):
    """CNN with a mean head and a std head: sigma = softplus(linear + 0.55) + 0.01 (paper)."""

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        layers, c_in = [], 6
        pad = 1 if config.name != "paper" else 0
        for c in config.channels:
            layers += [nn.Conv2d(c_in, c, 4, stride=2, padding=pad), nn.ReLU()]
            c_in = c
        self.conv = nn.Sequential(*layers)
        with torch.no_grad():
            flat = self.conv(torch.zeros(1, 6, config.resolution, config.resolution)).numel()
        self.mean = nn.Linear(flat, config.latent_dim)
        self.std = nn.Linear(flat, config.latent_dim)

    @property
    def feature_dim(self) -> int:
        return self.mean.in_features

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """``B x 6 x R x R`` -> the flattened conv features ``B x feature_dim``."""
        return self.conv(obs).flatten(1)

    def heads(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.mean(h), F.softplus(self.std(h) + STD_OFFSET) + STD_FLOOR

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``B x 6 x R x R`` -> (mean ``B x D``, std ``B x D``)."""
        return self.heads(self.features(obs))

    @torch.no_grad()
    def start_std_at(self, sigma: float) -> None:
        """Make sigma ``sigma`` (> STD_FLOOR) for every input: std head weights zeroed, its bias
        the inverse softplus of ``sigma - STD_FLOOR`` minus STD_OFFSET."""
        if not sigma > STD_FLOOR:
            raise ValueError(f"sigma must be > {STD_FLOOR} (the encoder's floor), got {sigma}")
        excess = torch.tensor(sigma - STD_FLOOR, dtype=torch.float64)
        self.std.weight.zero_()
        self.std.bias.fill_(float(excess.expm1().log()) - STD_OFFSET)


class Decoder(nn.Module):
    """Transposed CNN: latent ``B x D`` -> Bernoulli logits ``B x 6 x R x R``."""

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        self.config = config
        if config.name == "paper":
            # PlaNet decoder: linear -> 1024 x 1 x 1, deconv 5,5,6,6 stride 2 -> 64x64
            self.start, self.start_size = 1024, 1
            kernels = (5, 5, 6, 6)
            chans = (128, 64, 32, 6)
            layers, c_in = [], 1024
            for i, (k, c) in enumerate(zip(kernels, chans, strict=True)):
                layers.append(nn.ConvTranspose2d(c_in, c, k, stride=2))
                if i < len(kernels) - 1:
                    layers.append(nn.ReLU())
                c_in = c
        else:
            n = len(config.decoder_channels)
            self.start_size = config.resolution >> n
            self.start = config.decoder_channels[0]
            layers, c_in = [], self.start
            for c in config.decoder_channels[1:] + (6,):
                layers.append(nn.ConvTranspose2d(c_in, c, 4, stride=2, padding=1))
                layers.append(nn.ReLU())
                c_in = c
            layers.pop()  # no ReLU on the logits
        self.fc = nn.Linear(config.latent_dim, self.start * self.start_size**2)
        self.deconv = nn.Sequential(*layers)

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        h = self.fc(latent).view(-1, self.start, self.start_size, self.start_size)
        if self.config.name != "paper":
            h = F.relu(h)
        return self.deconv(h)
