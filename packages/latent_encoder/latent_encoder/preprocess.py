"""uint8 frames -> encoder input, shared by training, evaluation and the encoder node."""

from __future__ import annotations

import numpy as np
import torch


def frames_to_tensor(frames: np.ndarray, resolution: int) -> torch.Tensor:
    """uint8 ``N x H x W x 3`` RGB -> float32 ``N x 3 x R x R`` in [0, 1].

    Downsampling is an exact area average (H must be a multiple of R), so the same image always
    gives the same tensor.
    """
    frames = np.asarray(frames)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"expected uint8 N x H x W x 3 frames, got {frames.dtype} {frames.shape}")
    n, h, w, _ = frames.shape
    if h != w or h % resolution:
        raise ValueError(
            f"frames of {h}x{w} cannot be area-downsampled to {resolution}x{resolution}"
        )
    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float().div_(255.0)
    factor = h // resolution
    if factor > 1:
        x = torch.nn.functional.avg_pool2d(x, factor)
    return x


def stack_pairs(frames: torch.Tensor) -> torch.Tensor:
    """Per-frame tensors ``(T+1) x 3 x R x R`` -> observations ``T x 6 x R x R``: o_k = [i_{k-1}, i_k]."""
    return torch.cat([frames[:-1], frames[1:]], dim=1)


class FrameStacker:
    """Keeps the previous frame; ``push`` returns the two-frame observation ``6 x R x R``.

    After ``reset`` the first frame is paired with itself (the pendulum starts at rest).
    """

    def __init__(self, resolution: int) -> None:
        self.resolution = resolution
        self._previous: torch.Tensor | None = None

    def reset(self) -> None:
        self._previous = None

    def push(self, frame: np.ndarray) -> torch.Tensor:
        current = frames_to_tensor(frame[None], self.resolution)[0]
        previous = current if self._previous is None else self._previous
        self._previous = current
        return torch.cat([previous, current], dim=0)
