"""Live frame stream: malformed frames are dropped and counted, episodes reset the history."""

from pathlib import Path

import numpy as np
import pytest
import torch
from latent_encoder.checkpoint import CheckpointError, load_encoder
from latent_encoder.preprocess import FrameStacker
from latent_encoder.stream import EncoderConfig, Frame, LatentStream

from sim_bridge.env import PendulumEnv

MODEL = Path(__file__).resolve().parents[3] / "models" / "pendulum"
DT = 50_000_000


@pytest.fixture(scope="module")
def encoder():
    return load_encoder(MODEL)


@pytest.fixture(scope="module")
def frames():
    env = PendulumEnv("standard", image_size=64, seed=3)
    env.reset("random")
    out = []
    for _ in range(6):
        out.append(env.render().copy())
        env.step(1.0)
    env.close()
    return out


def frame(pixels, k, **overrides):
    f = Frame(k * DT, "rgb8", 64, 64, 64 * 3, pixels.tobytes())
    for key, value in overrides.items():
        setattr(f, key, value)
    return f


def test_matches_offline_encoding_and_resets_at_episode_end(encoder, frames):
    stream = LatentStream(encoder, EncoderConfig(step_wait=0.05))
    stacker = FrameStacker(encoder.network.resolution)
    out, _ = stream.push_frame(frame(frames[0], 0), now=0.0)
    assert len(out) == 1 and out[0].step == 0
    expected = encoder.encode(stacker.push(frames[0])[None])[0][0].numpy()
    np.testing.assert_allclose(out[0].mean, expected, atol=1e-6)
    # frame 1 waits for the StepInfo of frame 0, then is stacked with frame 0
    out, _ = stream.push_frame(frame(frames[1], 1), now=0.0)
    assert out == []
    out = stream.push_step(0 * DT, episode=0, step=0, episode_end=False)
    assert [o.step for o in out] == [1]
    expected = encoder.encode(stacker.push(frames[1])[None])[0][0].numpy()
    np.testing.assert_allclose(out[0].mean, expected, atol=1e-6)
    # frame 1 ended the episode: frame 2 starts episode 1 with a fresh history
    stream.push_step(1 * DT, episode=0, step=1, episode_end=True)
    out, _ = stream.push_frame(frame(frames[2], 2), now=0.0)
    assert (out[0].episode, out[0].step) == (1, 0)
    fresh = FrameStacker(encoder.network.resolution)
    expected = encoder.encode(fresh.push(frames[2])[None])[0][0].numpy()
    np.testing.assert_allclose(out[0].mean, expected, atol=1e-6)
    # one compute time per encoded frame (the node's encode_us_p50 / p95)
    assert len(stream.encode_seconds) == 3 and all(0 < t < 5 for t in stream.encode_seconds)


def test_frame_released_after_step_wait_without_step_info(encoder, frames):
    stream = LatentStream(encoder, EncoderConfig(step_wait=0.05))
    stream.push_frame(frame(frames[0], 0), now=0.0)
    out, _ = stream.push_frame(frame(frames[1], 1), now=1.0)
    assert out == [] and stream.poll(now=1.01) == []
    out = stream.poll(now=1.06)
    assert [o.step for o in out] == [1]
    assert stream.counters["frames_without_step_info"] == 1


@pytest.mark.parametrize(
    "overrides,reason",
    [
        ({"encoding": "bgr8"}, "encoding"),
        ({"width": 32}, "size"),
        ({"step": 64 * 3 + 4}, "step"),
        ({"data": b"\x00" * 100}, "data_length"),
    ],
)
def test_malformed_frames_are_dropped_and_counted(encoder, frames, overrides, reason):
    stream = LatentStream(encoder, EncoderConfig(step_wait=0.0))
    out, why = stream.push_frame(frame(frames[0], 0, **overrides), now=0.0)
    assert out == [] and why == reason and stream.dropped[reason] == 1
    out, why = stream.push_frame(frame(frames[1], 1), now=0.0)  # the stream goes on
    assert why is None and len(out) == 1 and out[0].step == 0


def test_duplicate_stamp_dropped_and_time_going_back_restarts(encoder, frames):
    stream = LatentStream(encoder, EncoderConfig(step_wait=0.0))
    stream.push_frame(frame(frames[0], 5), now=0.0)
    assert stream.push_frame(frame(frames[1], 5), now=0.0)[1] == "stamp"
    out, why = stream.push_frame(frame(frames[1], 1), now=0.0)
    assert why is None and out[0].step == 0 and stream.counters["restarts"] == 1


def test_corrupted_checkpoint_is_refused(tmp_path):
    for name in ("model.json", "model.safetensors"):
        (tmp_path / name).write_bytes((MODEL / name).read_bytes())
    data = bytearray((tmp_path / "model.safetensors").read_bytes())
    data[-10] ^= 0xFF
    (tmp_path / "model.safetensors").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="corrupted"):
        load_encoder(tmp_path)


def test_normalised_std_is_positive(encoder, frames):
    obs = FrameStacker(encoder.network.resolution).push(frames[0])[None]
    mean, std = encoder.encode(obs)
    assert mean.shape == std.shape == (1, encoder.network.latent_dim)
    assert torch.all(std > 0)
