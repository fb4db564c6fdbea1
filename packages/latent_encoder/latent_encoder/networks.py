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

    ``frame_code`` M > 0: the position-and-difference latent. The encoder's CNN sees one RGB
    frame at a time and gives it a code c of size M; the latent of the observation (f1, f2) is
    ``[c(f2), c(f2) - c(f1)]`` (``latent_dim`` = 2M), and the decoder draws each frame from its
    own code (c(f1) = first half - second half). Velocity is then the change of a per-frame
    code by construction - the latent cannot carry it in a twisted or squeezed way that the
    frames do not show - and each frame's code is a plain single-image auto-encoder's. 0: the
    paper's encoder of the six stacked channels.
    """

    name: str = "fast"
    resolution: int = 32
    channels: tuple[int, ...] = (16, 32, 64)
    latent_dim: int = 3
    decoder_channels: tuple[int, ...] = (64, 32, 16)
    frame_code: int = 0

    def __post_init__(self) -> None:
        if self.resolution not in (16, 32, 64, 128):
            raise ValueError(f"resolution must be 16, 32, 64 or 128, got {self.resolution}")
        if self.latent_dim < 1:
            raise ValueError(f"latent_dim must be >= 1, got {self.latent_dim}")
        if len(self.channels) < 2 or self.resolution >> len(self.channels) < 2:
            raise ValueError(
                f"{len(self.channels)} stride-2 layers do not fit resolution {self.resolution}"
            )
        if self.frame_code < 0 or (self.frame_code and self.latent_dim != 2 * self.frame_code):
            raise ValueError(
                f"frame_code must be 0 or M > 0 with latent_dim 2M, got frame_code "
                f"{self.frame_code}, latent_dim {self.latent_dim}"
            )

    @property
    def code_dim(self) -> int:
        """Size of what the CNN heads output per input: the frame code, or the latent."""
        return self.frame_code or self.latent_dim

    @property
    def input_channels(self) -> int:
        """Channels the CNN sees at once: one RGB frame (``frame_code``) or both (6)."""
        return 3 if self.frame_code else 6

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


def combine_codes(c1: torch.Tensor, c2: torch.Tensor) -> torch.Tensor:
    """Frame codes ``... x M`` of (f1, f2) -> the position-and-difference latent ``... x 2M``."""
    return torch.cat([c2, c2 - c1], dim=-1)


def split_latent(latent: torch.Tensor, m: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The inverse of ``combine_codes``: latent ``... x 2M`` -> (c1, c2)."""
    c2 = latent[..., :m]
    return c2 - latent[..., m:], c2


class Encoder(nn.Module):
    """CNN with a mean head and a std head: sigma = softplus(linear + 0.55) + 0.01 (paper).

    With ``frame_code`` the CNN and heads act on each frame; ``forward`` returns the latent's
    mean and its marginal std (sigma of c(f2), and sqrt(sigma1^2 + sigma2^2) for the
    difference), ``frame_codes`` the per-frame means and sigmas.
    """

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        self.frame_code = config.frame_code
        layers, c_in = [], config.input_channels
        pad = 1 if config.name != "paper" else 0
        for c in config.channels:
            layers += [nn.Conv2d(c_in, c, 4, stride=2, padding=pad), nn.ReLU()]
            c_in = c
        self.conv = nn.Sequential(*layers)
        with torch.no_grad():
            probe = torch.zeros(1, config.input_channels, config.resolution, config.resolution)
            flat = self.conv(probe).numel()
        self.mean = nn.Linear(flat, config.code_dim)
        self.std = nn.Linear(flat, config.code_dim)

    @property
    def feature_dim(self) -> int:
        return self.mean.in_features

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """``B x C x R x R`` (C: ``input_channels``) -> the conv features ``B x feature_dim``."""
        return self.conv(obs).flatten(1)

    def heads(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.mean(h), F.softplus(self.std(h) + STD_OFFSET) + STD_FLOOR

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``B x 6 x R x R`` -> (mean ``B x D``, std ``B x D``)."""
        if not self.frame_code:
            return self.heads(self.features(obs))
        (m1, m2), (s1, s2) = self.frame_codes(obs)
        return combine_codes(m1, m2), torch.cat([s2, (s1.square() + s2.square()).sqrt()], -1)

    def frame_codes(self, obs: torch.Tensor):
        """``B x 6 x R x R`` -> ((mean c(f1), mean c(f2)), (sigma c(f1), sigma c(f2))), each
        ``B x M`` (``frame_code`` networks only)."""
        b = obs.shape[0]
        mean, std = self.encode_frames(obs.reshape(b * 2, 3, *obs.shape[2:]))
        mean, std = mean.view(b, 2, -1), std.view(b, 2, -1)
        return (mean[:, 0], mean[:, 1]), (std[:, 0], std[:, 1])

    def encode_frames(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Single frames ``B x 3 x R x R`` -> code mean and sigma ``B x M`` (``frame_code``)."""
        if not self.frame_code:
            raise ValueError("encode_frames needs a frame_code network")
        return self.heads(self.features(frames))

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
    """Transposed CNN: latent ``B x D`` -> Bernoulli logits ``B x 6 x R x R``.

    With ``frame_code`` it draws one frame from one code (``decode_frames``) and ``forward``
    draws both frames of the latent's observation."""

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        self.config = config
        out = config.input_channels
        if config.name == "paper":
            # PlaNet decoder: linear -> 1024 x 1 x 1, deconv 5,5,6,6 stride 2 -> 64x64
            self.start, self.start_size = 1024, 1
            kernels = (5, 5, 6, 6)
            chans = (128, 64, 32, out)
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
            for c in config.decoder_channels[1:] + (out,):
                layers.append(nn.ConvTranspose2d(c_in, c, 4, stride=2, padding=1))
                layers.append(nn.ReLU())
                c_in = c
            layers.pop()  # no ReLU on the logits
        self.fc = nn.Linear(config.code_dim, self.start * self.start_size**2)
        self.deconv = nn.Sequential(*layers)

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        m = self.config.frame_code
        if not m:
            return self.decode_frames(latent)
        b = latent.shape[0]
        c1, c2 = split_latent(latent, m)
        frames = self.decode_frames(torch.stack([c1, c2], 1).reshape(b * 2, m))
        return frames.reshape(b, 6, *frames.shape[2:])

    def decode_frames(self, codes: torch.Tensor) -> torch.Tensor:
        """Codes ``B x code_dim`` -> logits ``B x C x R x R`` (C: ``input_channels``)."""
        h = self.fc(codes).view(-1, self.start, self.start_size, self.start_size)
        if self.config.name != "paper":
            h = F.relu(h)
        return self.deconv(h)
