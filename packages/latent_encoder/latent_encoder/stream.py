"""Camera frames -> latents for a live stream, without ROS: checks, episode tracking, stacking.

The sim publishes the StepInfo of frame k (with ``episode_end`` on an episode's last frame)
just before frame k+1, on another topic. A frame is therefore encoded once the StepInfo of the
previous frame is known (or after ``step_wait`` seconds without it), so the first frame of an
episode is never stacked with the last frame of the one before.
"""

from __future__ import annotations

import time
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from latent_encoder.checkpoint import LoadedEncoder
from latent_encoder.preprocess import FrameStacker

DROP_REASONS = ("encoding", "size", "step", "data_length", "stamp")


@dataclass(frozen=True)
class EncoderConfig:
    """latent_encoder node parameters."""

    model: str = "models/pendulum"
    image_size: int = 64
    step_wait: float = 0.05
    threads: int = 1
    qos_depth: int = 100

    def __post_init__(self) -> None:
        if not 16 <= self.image_size <= 1024:
            raise ValueError(f"image_size must be in [16, 1024], got {self.image_size}")
        if self.step_wait < 0:
            raise ValueError(f"step_wait must be >= 0 s, got {self.step_wait}")
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")
        if self.qos_depth < 1:
            raise ValueError(f"qos_depth must be >= 1, got {self.qos_depth}")


DESCRIPTIONS = {
    "model": "model folder (model.json + model.safetensors); only the encoder is loaded",
    "image_size": "expected square camera image size; other sizes are dropped and counted",
    "step_wait": "seconds a frame may wait for the previous frame's sim/step before it is "
    "encoded without it (0 = never wait, e.g. a camera without sim_bridge)",
    "threads": "torch threads for the encoder",
    "qos_depth": "history depth of the image subscription and latent publisher",
}


@dataclass
class Frame:
    stamp: int  # nanoseconds
    encoding: str
    height: int
    width: int
    step: int
    data: bytes


@dataclass
class LatentOut:
    stamp: int
    mean: np.ndarray
    std: np.ndarray
    episode: int
    step: int


def check_frame(frame: Frame, size: int) -> str | None:
    """The reason a frame cannot be encoded (one of DROP_REASONS), or None."""
    if frame.encoding != "rgb8":
        return "encoding"
    if frame.height != size or frame.width != size:
        return "size"
    if frame.step != frame.width * 3:
        return "step"
    if len(frame.data) != frame.height * frame.step:
        return "data_length"
    return None


class LatentStream:
    """Feeds frames and step events; returns latents in frame order."""

    def __init__(self, encoder: LoadedEncoder, config: EncoderConfig) -> None:
        self.encoder, self.config = encoder, config
        self.stacker = FrameStacker(encoder.network.resolution)
        self.dropped: Counter[str] = Counter()
        self.counters: Counter[str] = Counter()
        self._last_stamp: int | None = None  # newest encoded frame
        self._episode, self._step = 0, -1
        # the newest StepInfo: (stamp, episode, step, episode_end)
        self._info: tuple[int, int, int, bool] | None = None
        self._pending: tuple[Frame, float] | None = None
        # seconds each of the newest encodings took (stacking and the network's forward pass)
        self.encode_seconds: deque[float] = deque(maxlen=1000)

    @property
    def waiting(self) -> bool:
        """A frame is waiting for the step information of the frame before it."""
        return self._pending is not None

    # -- inputs -----------------------------------------------------------------------------
    def push_step(self, stamp: int, episode: int, step: int, episode_end: bool) -> list[LatentOut]:
        if self._info is None or stamp >= self._info[0]:
            self._info = (stamp, episode, step, episode_end)
        return self._release(now=None)

    def push_frame(self, frame: Frame, now: float) -> tuple[list[LatentOut], str | None]:
        """Returns the latents now ready and the drop reason of ``frame`` (None if accepted)."""
        reason = check_frame(frame, self.config.image_size)
        if reason is None and self._last_stamp is not None and frame.stamp <= self._last_stamp:
            if frame.stamp == self._last_stamp:
                reason = "stamp"  # a duplicate
            else:
                self._restart()  # time went backwards: a restarted sim, not this stream
        if reason is not None:
            self.dropped[reason] += 1
            return [], reason
        out = []
        if self._pending is not None:  # a newer frame supersedes a still-waiting one
            out.extend(self._encode(self._pending[0], known=False))
        self._pending = (frame, now)
        return out + self._release(now), None

    def poll(self, now: float) -> list[LatentOut]:
        """Encode a frame that waited longer than ``step_wait`` for its step information."""
        return self._release(now)

    # -- internals --------------------------------------------------------------------------
    def _restart(self) -> None:
        self.counters["restarts"] += 1
        self.stacker.reset()
        self._last_stamp, self._info, self._episode, self._step = None, None, 0, -1

    def _ready(self) -> bool:
        if self._last_stamp is None or self.config.step_wait == 0:
            return True
        return self._info is not None and self._info[0] >= self._last_stamp

    def _release(self, now: float | None) -> list[LatentOut]:
        if self._pending is None:
            return []
        frame, arrived = self._pending
        if self._ready():
            self._pending = None
            return self._encode(frame, known=True)
        if now is not None and now - arrived >= self.config.step_wait:
            self._pending = None
            self.counters["frames_without_step_info"] += 1
            return self._encode(frame, known=False)
        return []

    def _encode(self, frame: Frame, known: bool) -> list[LatentOut]:
        info = self._info
        if self._last_stamp is None:
            # the first frame of this stream: take the episode from the newest step event
            self._episode, self._step = (info[1] + int(info[3]), 0) if info else (0, 0)
            self.stacker.reset()
        elif known and info is not None and info[0] == self._last_stamp and info[3]:
            self._episode, self._step = info[1] + 1, 0  # the previous frame ended its episode
            self.stacker.reset()
        else:
            self._step += 1
        started = time.perf_counter()
        pixels = np.frombuffer(frame.data, np.uint8).reshape(frame.height, frame.width, 3).copy()
        obs = self.stacker.push(pixels)
        mean, std = self.encoder.encode(obs[None])
        self.encode_seconds.append(time.perf_counter() - started)
        self._last_stamp = frame.stamp
        self.counters["encoded"] += 1
        return [LatentOut(frame.stamp, mean[0].numpy(), std[0].numpy(), self._episode, self._step)]
