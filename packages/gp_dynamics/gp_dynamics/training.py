"""Joint training of encoder, decoder, transition GPs and reward GP (DLGPD eq. 3 + SNR penalty).

Per batch of whole episodes (every observation encoded once, consecutive pairs as transitions):

    loss = BCE(decoder(s'), o')                    (I)   reconstruction, one reparametrised sample
         - sum_d log sigma_d(o')                   (II)  encoder entropy (up to a constant)
         - sum_d MLL_d(S' | S, A) / N              (III) transition GPs on batch-standardised S, S'
         - MLL(R | sg(S), A) / N                   (IV)  reward GP, no gradient into the encoder
         + sum_k (log SNR_k / log 10)^8            SNR penalty (appendix B)

averaged per transition. Latents are standardised batch-wise for the GPs; after training the
statistics of the encoder means over the whole training set are stored in the model.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from latent_encoder.networks import CONFIGS, STD_FLOOR, NetworkConfig, combine_codes
from torch.nn import functional as F

from gp_dynamics.data import Rollouts
from gp_dynamics.evidence import build_evidence, encode_rollouts
from gp_dynamics.fitness import (
    ALIAS_GAP,
    ALIAS_NEIGHBOURS,
    VERDICT_EPISODES,
    margin,
    plateau_summary,
)
from gp_dynamics.gps import (
    enforce_noise_floor,
    hyperparameters,
    marginal_log_likelihood,
    snr_penalty,
)
from gp_dynamics.model import DLGPDModel, Dynamics
from gp_dynamics.posterior import MEAN_IDENTITY, GPHyper, GPPosterior


def _half_cosine(first: float, last: float, epoch: int, epochs: int) -> float:
    """``first`` at epoch 0 down a half cosine to ``last`` at epoch ``epochs - 1``."""
    if epochs == 1:
        return first
    progress = epoch / (epochs - 1)
    return last + 0.5 * (first - last) * (1.0 + math.cos(math.pi * progress))


# epochs whose lowest reconstruction the plateau check compares (TrainConfig.plateau_check)
PLATEAU_WINDOW = 5


def plateau_stuck(reconstructions: list[float], check: int, drop: float) -> dict:
    """The plateau check after epoch ``check`` (1-based) of a run's per-epoch reconstruction
    terms: ``ratio`` = the lowest of epochs ``check - PLATEAU_WINDOW + 1 .. check`` over the
    lowest of the ``PLATEAU_WINDOW`` epochs up to ``check // 2``; ``stuck`` when it is above
    ``1 - drop`` (the reconstruction did not fall by ``drop`` over the second half)."""
    if len(reconstructions) < check or check < 2 * PLATEAU_WINDOW:
        raise ValueError(
            f"the plateau check after epoch {check} needs {check} >= {2 * PLATEAU_WINDOW} "
            f"epochs, got {len(reconstructions)}"
        )
    half = check // 2
    recent = min(reconstructions[check - PLATEAU_WINDOW : check])
    earlier = min(reconstructions[half - PLATEAU_WINDOW : half])
    ratio = recent / earlier if earlier > 0 else float("inf")
    return {
        "epoch": check,
        "reconstruction": recent,
        "half_way_epoch": half,
        "half_way_reconstruction": earlier,
        "ratio": ratio,
        "drop": drop,
        "stuck": not ratio <= 1.0 - drop,
    }


# how the candidate phase ranks initialisations (TrainConfig.candidate_score)
CANDIDATE_SCORES = ("verdict", "loss")


@dataclass(frozen=True)
class TrainConfig:
    """Training recipe. ``paper``: 64x64 paper networks, batch 1024, Adam 1e-3, 2000 epochs.

    ``fast`` (default): 32x32 network, batch 512, Adam 3e-3, and the transition-GP term weighted
    by 20 - with weight 1 the encoder had not learned the velocity after 60 epochs.

    ``verdict_episodes``: the fitness verdict judges this many episodes outside the
    validation's GP evidence (``verdict_order``: the ``validation_episodes`` held-out ones, then
    training episodes); they are predicted, not trained on, so the training is unchanged.
    ``final_learning_rate``: the learning rate decays along a half cosine from
    ``learning_rate`` at the first epoch to this at the last (None: constant).
    ``select_every``: every that many epochs from ``select_from`` x ``epochs`` on, the model is
    validated (open-loop latent RMSE and image MAE at ``validation_horizon`` on the verdict
    set, the numbers the fitness verdict judges) and the checkpoint with the best
    verdict margin (the larger of the two over its threshold) is the one kept (0: the last
    epoch's weights, whatever they predict).
    ``transition_warmup``: the transition-GP weight rises linearly from
    ``transition_weight / transition_warmup`` at the first epoch to ``transition_weight`` at epoch
    ``transition_warmup`` (0: the full weight from the start), so the reconstruction shapes the
    latent space before the GP term pulls on it.
    ``latent_dim``: the latent size (0: the network's, 3 for ``fast`` and ``paper``).
    ``frame_code``: M > 0 makes the network's latent the position-and-difference one
    (``NetworkConfig.frame_code``: each frame's code of size M and its change, latent size 2M;
    ``latent_dim`` must then be 0 or 2M); 0: the stacked-frame encoder.
    ``final_transition_weight``: the transition-GP weight decays along a half cosine from
    ``transition_weight`` at the first epoch to this at the last (None: constant).
    ``sample_noise``: the reparametrised latent sample's standard deviation is at least this
    fraction of the batch's spread of encoder means, per dimension (0: the encoder's own
    sigma, whose floor of 0.01 is absolute): squeezing a region of the latent space below the
    noise then costs reconstruction.
    ``motion_weight``: each pixel's reconstruction term is weighted by 1 + this x its change
    between the observation's two frames (mean over colour channels, in [0, 1]; 0: plain BCE).
    The velocity is visible only in the few pixels the pole moved over, so plain BCE barely
    pays for a latent that blurs it; weighting them makes the velocity matter to (I).
    ``initial_std``: the encoder's sigma at initialisation, the same for every input (its std
    head's weights zeroed, its bias set to match; None: the paper's initialisation, sigma about
    1 and input-dependent). Every trained encoder ends with sigma at its 0.01 floor; starting
    there makes the first epochs a deterministic auto-encoder instead of a race between the
    latent means growing and sigma shrinking.
    ``multistep_weight``: weight of the held-out open-loop term (``multistep_loss``): the
    transition GP conditioned on half of the batch's episodes predicts the other half
    ``multistep_horizon`` steps ahead (0: off, the paper's one-step objective alone).
    ``predict_weight``: weight of decoding those open-loop predictions (``predicted_frames``):
    each predicted latent is decoded and scored against the observation it predicts, by the
    reconstruction's BCE per observation, averaged over the horizons (0: off). The latent-space
    term can be lowered by a latent that drops what is hard to predict (a velocity); this one is
    lowered only by a latent from which the future frames follow.
    ``candidates``: train that many initialisations for ``candidate_epochs`` epochs each and
    continue the best (see ``train``). ``candidate_score``: how the best is chosen, ``verdict``
    (the held-out open-loop verdict margin) or ``loss`` (the training objective of the
    candidate's last epoch: the classic best-of-restarts rule; runs that control leave the
    auto-encoder's blank plateau within a few epochs, runs that fail stay on it for 10-15).
    ``plateau_check``: after this epoch (0: never) the run stops when its reconstruction term is
    stuck - the lowest of its last ``PLATEAU_WINDOW`` epochs is not at least ``plateau_drop``
    (a fraction) below the lowest of the ``PLATEAU_WINDOW`` epochs up to half-way
    (``plateau_stuck``); a stopped run is judged unfit, so ``dlgpd train --retries`` moves on to
    the next seed without spending the rest of the epochs. The runs of issue 15's study that
    control all sit on a reconstruction plateau (about 250 for the pendulum) until epoch 40-55
    and are 28-29 % below it by epoch 70; the one that never left it was 3 % below.
    """

    network: str = "fast"
    epochs: int = 250
    batch_transitions: int = 512
    learning_rate: float = 3e-3
    transition_weight: float = 20.0
    seed: int = 0
    validation_episodes: int = 10
    validation_evidence: int = 50
    validation_horizon: int = 10
    verdict_episodes: int = VERDICT_EPISODES
    threads: int = 2
    final_learning_rate: float | None = None
    select_every: int = 0
    select_from: float = 0.4
    candidates: int = 1
    candidate_epochs: int = 30
    candidate_score: str = "verdict"
    transition_warmup: int = 0
    latent_dim: int = 0
    multistep_weight: float = 0.0
    multistep_horizon: int = 10
    predict_weight: float = 0.0
    final_transition_weight: float | None = None
    sample_noise: float = 0.0
    motion_weight: float = 0.0
    initial_std: float | None = None
    plateau_check: int = 0
    plateau_drop: float = 0.1
    frame_code: int = 0

    def __post_init__(self) -> None:
        if self.network not in CONFIGS:
            raise ValueError(f"network must be one of {sorted(CONFIGS)}, got {self.network!r}")
        for name in ("epochs", "batch_transitions", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")
        if self.final_learning_rate is not None and not self.final_learning_rate > 0:
            raise ValueError(f"final_learning_rate must be > 0, got {self.final_learning_rate}")
        if self.latent_dim < 0:
            raise ValueError(f"latent_dim must be >= 0 (0: the network's), got {self.latent_dim}")
        if self.frame_code < 0:
            raise ValueError(f"frame_code must be >= 0 (0: off), got {self.frame_code}")
        if self.frame_code and self.latent_dim not in (0, 2 * self.frame_code):
            raise ValueError(
                f"frame_code {self.frame_code} makes the latent {2 * self.frame_code} wide; "
                f"latent_dim {self.latent_dim} does not fit (leave it 0)"
            )
        if self.frame_code and self.motion_weight:
            raise ValueError("motion_weight is for the stacked-frame encoder, not frame_code")
        if not self.transition_weight > 0:
            raise ValueError(f"transition_weight must be > 0, got {self.transition_weight}")
        if self.final_transition_weight is not None and not self.final_transition_weight > 0:
            raise ValueError(
                f"final_transition_weight must be > 0, got {self.final_transition_weight}"
            )
        if not 0.0 <= self.sample_noise < 1.0:
            raise ValueError(f"sample_noise must be in [0, 1), got {self.sample_noise}")
        if self.initial_std is not None and not self.initial_std > STD_FLOOR:
            raise ValueError(
                f"initial_std must be > {STD_FLOOR} (the encoder's floor), got {self.initial_std}"
            )
        if not self.motion_weight >= 0:
            raise ValueError(f"motion_weight must be >= 0, got {self.motion_weight}")
        if self.multistep_weight < 0 or self.multistep_horizon < 1:
            raise ValueError(
                f"multistep_weight must be >= 0 and multistep_horizon >= 1, got "
                f"{self.multistep_weight}, {self.multistep_horizon}"
            )
        if not self.predict_weight >= 0:
            raise ValueError(f"predict_weight must be >= 0, got {self.predict_weight}")
        if self.transition_warmup < 0:
            raise ValueError(f"transition_warmup must be >= 0, got {self.transition_warmup}")
        if self.select_every < 0:
            raise ValueError(f"select_every must be >= 0, got {self.select_every}")
        if self.candidates < 1 or self.candidate_epochs < 1:
            raise ValueError(
                f"candidates and candidate_epochs must be >= 1, got {self.candidates}, "
                f"{self.candidate_epochs}"
            )
        if self.candidate_score not in CANDIDATE_SCORES:
            raise ValueError(
                f"candidate_score must be one of {CANDIDATE_SCORES}, got {self.candidate_score!r}"
            )
        if not 0.0 <= self.select_from <= 1.0:
            raise ValueError(f"select_from must be in [0, 1], got {self.select_from}")
        if self.plateau_check and not 2 * PLATEAU_WINDOW <= self.plateau_check <= self.epochs:
            raise ValueError(
                f"plateau_check must be 0 (off) or in [{2 * PLATEAU_WINDOW}, epochs = "
                f"{self.epochs}], got {self.plateau_check}"
            )
        if not 0.0 < self.plateau_drop < 1.0:
            raise ValueError(f"plateau_drop must be in (0, 1), got {self.plateau_drop}")

    def learning_rate_at(self, epoch: int) -> float:
        """The learning rate of ``epoch`` (0-based)."""
        if self.final_learning_rate is None:
            return self.learning_rate
        return _half_cosine(self.learning_rate, self.final_learning_rate, epoch, self.epochs)

    def network_config(self) -> NetworkConfig:
        """The architecture: the named network, with ``frame_code`` M when set (latent 2M), else
        with ``latent_dim`` when set (0: its own)."""
        network = CONFIGS[self.network]
        if self.frame_code:
            return dataclasses.replace(
                network, frame_code=self.frame_code, latent_dim=2 * self.frame_code
            )
        if self.latent_dim:
            network = dataclasses.replace(network, latent_dim=self.latent_dim)
        return network

    def transition_weight_at(self, epoch: int) -> float:
        """The transition-GP weight of ``epoch`` (0-based)."""
        weight = self.transition_weight
        if self.final_transition_weight is not None:
            weight = _half_cosine(weight, self.final_transition_weight, epoch, self.epochs)
        if not self.transition_warmup:
            return weight
        return weight * min(1.0, (epoch + 1) / self.transition_warmup)

    def selects_at(self, epoch: int) -> bool:
        """Whether the model is validated for checkpoint selection after ``epoch`` (1-based)."""
        if not self.select_every:
            return False
        first = max(1, math.ceil(self.select_from * self.epochs))
        return epoch == self.epochs or (epoch >= first and epoch % self.select_every == 0)


# `dlgpd train --config NAME`. ``fast``, the default, is the position-and-difference latent of
# issue 15's study (README "Training": ten runs on two fresh bags; its models are planned with
# PlannerConfig's horizon); ``stacked`` is the stacked-frame encoder of the models before it (250
# epochs at a constant rate; the models of the study before, docs/NOTEBOOK.md "Why retraining fails").
PRESETS = {
    "fast": TrainConfig(
        epochs=140, final_learning_rate=3e-4, select_every=10, frame_code=2, initial_std=0.0101
    ),
    "stacked": TrainConfig(),
    "paper": TrainConfig(
        network="paper",
        epochs=2000,
        batch_transitions=1024,
        learning_rate=1e-3,
        transition_weight=1.0,
    ),
}


@dataclass
class EpochLog:
    epoch: int
    loss: float
    reconstruction: float
    entropy: float
    transition_mll: float
    reward_mll: float
    snr: float
    seconds: float
    multistep: float = 0.0
    predict: float = 0.0


def _batch_statistics(s: torch.Tensor, s2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    both = torch.cat([s, s2])
    return both.mean(0), both.std(0).clamp_min(1e-6)


def _standardise(s: torch.Tensor, s2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    mean, std = _batch_statistics(s, s2)
    return (s - mean) / std, (s2 - mean) / std


def reparametrised_sample(
    mean: torch.Tensor, std: torch.Tensor, sample_noise: float = 0.0
) -> torch.Tensor:
    """mean + sigma * eps, with sigma = max(std, ``sample_noise`` x the batch's per-dimension
    spread of ``mean``) (the floor carries no gradient)."""
    if sample_noise:
        std = torch.maximum(std, sample_noise * mean.detach().std(0))
    return mean + std * torch.randn_like(std)


def motion_weights(obs: torch.Tensor, motion_weight: float) -> torch.Tensor:
    """Per-pixel reconstruction weights of two-frame observations ``N x 2C x R x R``:
    1 + ``motion_weight`` x |second frame - first| (mean over the C colour channels), the same
    for both frames' channels; ``N x 2C x R x R``."""
    c = obs.shape[1] // 2
    motion = (obs[:, c:] - obs[:, :c]).abs().mean(1, keepdim=True)
    return (1.0 + motion_weight * motion).expand_as(obs)


def observation_bce(logits, target, motion_weight: float = 0.0) -> torch.Tensor:
    """Summed BCE of decoded ``logits`` against ``target`` observations, each pixel weighted by
    ``motion_weights`` when ``motion_weight`` > 0 (the reconstruction's and the predictions')."""
    weight = motion_weights(target, motion_weight) if motion_weight else None
    return F.binary_cross_entropy_with_logits(logits, target, weight=weight, reduction="sum")


def batch_loss(
    model: DLGPDModel,
    obs: torch.Tensor,
    actions: torch.Tensor,
    rewards: torch.Tensor,
    transition_weight: float = 1.0,
    multistep_weight: float = 0.0,
    multistep_horizon: int = 10,
    sample_noise: float = 0.0,
    motion_weight: float = 0.0,
    predict_weight: float = 0.0,
):
    """Loss terms of one batch: ``obs`` E x (T+1) x 6 x R x R, ``actions`` E x T x K, ``rewards`` E x T."""
    e, t1 = obs.shape[:2]
    n = e * (t1 - 1)
    if model.network.frame_code:
        latent, reconstruction, entropy = _frame_code_terms(model, obs, sample_noise)
    else:
        flat = obs.reshape(e * t1, *obs.shape[2:])
        mean, std = model.encoder(flat)
        sample = reparametrised_sample(mean, std, sample_noise)
        latent = sample.reshape(e, t1, -1)
        # (I) reconstruction of O' and (II) entropy of q(S' | O')
        next_idx = torch.arange(e * t1).reshape(e, t1)[:, 1:].reshape(-1)
        logits = model.decoder(sample[next_idx])
        target = flat[next_idx]
        reconstruction = observation_bce(logits, target, motion_weight) / n
        entropy = std[next_idx].log().sum(-1).mean()
    s = latent[:, :-1].reshape(-1, model.latent_dim)
    s2 = latent[:, 1:].reshape(-1, model.latent_dim)
    a = actions.reshape(-1, model.action_dim)
    r = rewards.reshape(-1)

    # (III) transition GPs on batch-standardised latents
    sn, s2n = _standardise(s, s2)
    x = torch.cat([sn, a], dim=1)
    gp = model.transition
    xb = gp.batched_inputs(x)
    transition_mll = marginal_log_likelihood(gp, xb, s2n.T)

    # (IV) reward GP, no gradient into the encoder
    xr = torch.cat([sn.detach(), a], dim=1)
    rg = model.reward
    reward_mll = marginal_log_likelihood(rg, xr, r)

    snr = snr_penalty(gp) + snr_penalty(rg)
    loss = reconstruction - entropy - transition_weight * transition_mll - reward_mll + snr
    multistep = torch.zeros(())
    predict = torch.zeros(())
    if (multistep_weight or predict_weight) and e >= 2:
        centre, scale = _batch_statistics(s, s2)
        multistep, predicted = open_loop(gp, (latent - centre) / scale, actions, multistep_horizon)
        if multistep_weight:
            loss = loss + multistep_weight * multistep
        if predict_weight:
            predicted = [p * scale + centre for p in predicted]
            predict = predicted_frames(model, predicted, obs, motion_weight)
            loss = loss + predict_weight * predict
    return loss, {
        "reconstruction": reconstruction.item(),
        "entropy": entropy.item(),
        "transition_mll": transition_mll.item(),
        "reward_mll": reward_mll.item(),
        "snr": snr.item(),
        "multistep": multistep.item(),
        "predict": predict.item(),
    }


def _frame_code_terms(model: DLGPDModel, obs: torch.Tensor, sample_noise: float):
    """Latent samples ``E x (T+1) x 2M``, (I) and (II) of a ``frame_code`` network.

    Each of the episode's T + 2 frames is encoded once and its code sampled once, so the
    latents of neighbouring observations share the sample of their common frame. (I) is the
    same sum as the stacked network's - over the two frames of every O'_t, t = 1..T, so the
    inner frames count twice - divided by the T transitions per episode; (II) is the entropy
    of q(S'_t | O'_t), the sum of both frames' log sigmas (the latent is a volume-preserving
    linear map of the two codes), averaged over t.
    """
    e, t1 = obs.shape[:2]
    m = model.network.frame_code
    frames = torch.cat([obs[:, :1, :3], obs[:, :, 3:]], dim=1)  # E x (T+2) x 3 x R x R
    flat = frames.reshape(-1, *frames.shape[2:])
    mean, std = model.encoder.encode_frames(flat)
    codes = reparametrised_sample(mean, std, sample_noise).view(e, t1 + 1, m)
    latent = combine_codes(codes[:, :-1], codes[:, 1:])
    logits = model.decoder.decode_frames(codes[:, 1:].reshape(-1, m))
    target = frames[:, 1:].reshape(-1, *frames.shape[2:])
    per_frame = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    per_frame = per_frame.sum((1, 2, 3)).view(e, t1)
    counts = torch.full((t1,), 2.0)
    counts[0] = counts[-1] = 1.0
    reconstruction = (per_frame * counts).sum() / (e * (t1 - 1))
    log_sigma = std.log().sum(-1).view(e, t1 + 1)
    entropy = (log_sigma[:, 1:-1] + log_sigma[:, 2:]).mean()
    return latent, reconstruction, entropy


def multistep_loss(gp, latent: torch.Tensor, actions: torch.Tensor, horizon: int) -> torch.Tensor:
    """Held-out open-loop error of the transition GP (``open_loop``'s first value)."""
    return open_loop(gp, latent, actions, horizon)[0]


def open_loop(gp, latent: torch.Tensor, actions: torch.Tensor, horizon: int):
    """Held-out open-loop error of the transition GP, differentiable in latents and GP, and
    the predictions behind it.

    ``latent`` E x (T+1) x D (batch-standardised samples), ``actions`` E x T x K. The GP mean
    (identity prior mean, current hyperparameters) conditioned on the transitions of the first
    half of the episodes is rolled forward from every step of the second half that leaves
    ``horizon`` steps (at most T), with the recorded actions; returns the mean squared error
    against that half's latents over all steps, horizons and dimensions. Training points are
    interpolated almost exactly by the GP, so the one-step MLL cannot see how predictions
    compound away from them; this term does (what the fitness verdict measures).
    The predictions: one ``(E - E//2) * S x D`` tensor per horizon h = 1..H (S = T + 1 - H
    starts; episode-major), of the query half's latents at steps h .. h + S - 1.
    """
    e, t1, d = latent.shape
    horizon = min(horizon, t1 - 1)
    half = e // 2
    evidence, query = latent[:half], latent[half:]
    x = torch.cat(
        [evidence[:, :-1].reshape(-1, d), actions[:half].reshape(-1, actions.shape[-1])], 1
    )
    hyper = GPHyper(**hyperparameters(gp, detach=False), mean=MEAN_IDENTITY)
    posterior = GPPosterior(hyper, x, evidence[:, 1:].reshape(-1, d).T, dtype=latent.dtype)
    starts = t1 - horizon  # step t leaves horizon steps when t + horizon <= T
    state = query[:, :starts].reshape(-1, d)
    q_actions = actions[half:]
    error = torch.zeros((), dtype=latent.dtype)
    predicted = []
    for h in range(horizon):
        a = q_actions[:, h : h + starts].reshape(-1, q_actions.shape[-1])
        state = posterior.mean(torch.cat([state, a], 1)).T
        target = query[:, h + 1 : h + 1 + starts].reshape(-1, d)
        error = error + (state - target).pow(2).mean()
        predicted.append(state)
    return error / horizon, predicted


def predicted_frames(
    model: DLGPDModel, predicted: list, obs: torch.Tensor, motion_weight: float = 0.0
) -> torch.Tensor:
    """The decoder's BCE of ``open_loop``'s predictions (here in latent units) against the
    observations they predict, per observation, averaged over the horizons.

    ``obs`` is the batch's E x (T+1) x 6 x R x R. A stacked-frame network decodes the whole
    predicted observation (weighted by ``motion_weights`` as the reconstruction is); a
    ``frame_code`` network decodes the newer frame from the predicted code (the latent's first M).
    """
    e, t1 = obs.shape[:2]
    query = obs[e // 2 :]
    horizon = len(predicted)
    starts = t1 - horizon
    m = model.network.frame_code
    total = torch.zeros(())
    for h, state in enumerate(predicted):
        target = query[:, h + 1 : h + 1 + starts].reshape(-1, *obs.shape[2:])
        if m:
            bce = observation_bce(model.decoder.decode_frames(state[:, :m]), target[:, 3:])
        else:
            bce = observation_bce(model.decoder(state), target, motion_weight)
        total = total + bce / len(target)
    return total / horizon


STATE_FILE = "train_state.pt"


class ResumeError(RuntimeError):
    """A training state that cannot be resumed (missing, damaged, or from another run)."""


def save_state(path: Path, state: dict) -> None:
    """Write a per-epoch training state atomically (a kill mid-write keeps the previous one)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_state_file(path: Path, fingerprint: dict) -> dict:
    """The saved state of a run with the same recipe and data; ResumeError otherwise."""
    if not path.is_file():
        raise ResumeError(
            f"no training state {path} to resume (was the run started with --out there?)"
        )
    try:
        state = torch.load(path, weights_only=True)
    except Exception as exc:  # noqa: BLE001 (a damaged file: say so, do not guess)
        raise ResumeError(
            f"training state {path} is damaged ({exc}); start again without --resume"
        ) from None
    if state.get("fingerprint") != fingerprint:
        raise ResumeError(
            f"{path} belongs to another run (recipe or data differ: saved "
            f"{state.get('fingerprint')}, now {fingerprint}); resume with the same command"
        )
    return state


def _rng_states(generator: torch.Generator) -> dict:
    return {"generator": generator.get_state(), "torch": torch.get_rng_state()}


def _fresh_model(network, action_dim, train_set, per_episode, config, init) -> DLGPDModel:
    """A model initialised from the global torch RNG (or ``init``'s weights), in train mode."""
    model = DLGPDModel(network, action_dim)
    if init is not None:
        if init.network != network or init.action_dim != model.action_dim:
            raise ValueError(
                f"--init model has network {init.network.name} / action_dim {init.action_dim}, "
                f"this run {network.name} / {model.action_dim}"
            )
        model.load_state_dict(init.state_dict())
        model.minimum_reward.fill_(min(float(init.minimum_reward), float(train_set.rewards.min())))
    else:
        if config.initial_std is not None:
            model.encoder.start_std_at(config.initial_std)
        model.minimum_reward.fill_(float(train_set.rewards.min()))
        model.reward.initialise(
            train_set.rewards[: max(1, config.batch_transitions // per_episode)].reshape(-1),
            float(train_set.rewards.min()),
        )
    model.train()
    return model


def _train_epoch(model, optimiser, generator, train_set: Rollouts, config, epoch: int) -> EpochLog:
    started = time.monotonic()
    for group in optimiser.param_groups:
        group["lr"] = config.learning_rate_at(epoch)
    per_episode = train_set.actions.shape[1]
    episodes_per_batch = max(1, config.batch_transitions // per_episode)
    perm = torch.randperm(train_set.episodes, generator=generator)
    sums = dict.fromkeys(TERMS, 0.0)
    batches = 0
    for start in range(0, train_set.episodes, episodes_per_batch):
        idx = perm[start : start + episodes_per_batch]
        if len(idx) < max(2, episodes_per_batch // 2):
            continue  # a tiny remainder batch makes a poor GP subset
        obs = train_set.observations(idx)
        loss, terms = batch_loss(
            model,
            obs,
            train_set.actions[idx],
            train_set.rewards[idx],
            config.transition_weight_at(epoch),
            config.multistep_weight,
            config.multistep_horizon,
            config.sample_noise,
            config.motion_weight,
            config.predict_weight,
        )
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        enforce_noise_floor(model.transition)
        enforce_noise_floor(model.reward)
        sums["loss"] += loss.item()
        for k, v in terms.items():
            sums[k] += v
        batches += 1
    means = {k: sums[k] / max(1, batches) for k in TERMS}
    return EpochLog(epoch=epoch + 1, seconds=time.monotonic() - started, **means)


def candidate_seed(seed: int, index: int) -> int:
    """The seed of candidate ``index`` (0 is the run's own seed)."""
    return seed + CANDIDATE_SEED_STRIDE * index


CANDIDATE_SEED_STRIDE = 1000


def train(
    rollouts: Rollouts,
    config: TrainConfig,
    progress=None,
    log=print,
    init: DLGPDModel | None = None,
    state_path: Path | None = None,
    resume: bool = False,
    fingerprint: dict | None = None,
) -> tuple[DLGPDModel, list[EpochLog], dict]:
    """Train on all but ``config.validation_episodes`` rollouts; returns model, logs, validation.

    ``init``: start from this model's weights (fine-tuning; same architecture). ``state_path``:
    write the complete training state (weights, optimiser, random generators, logs) there
    after every epoch; with ``resume`` continue from it. A resumed run does exactly the
    computations the uninterrupted run would have done, so it ends with the same weights
    (on the same machine, library versions and thread count).

    With ``config.candidates`` > 1, that many initialisations (seeds ``seed``, ``seed + 1000``,
    ...) first train ``candidate_epochs`` epochs each; the one with the lowest score (the
    held-out verdict margin, or with ``candidate_score="loss"`` the last epoch's training loss)
    continues to ``epochs`` (the others are dropped). A run killed during
    this phase cannot be resumed (its state is written from the first epoch after it).
    """
    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    torch.set_num_threads(config.threads)
    network = config.network_config()
    if rollouts.frames.shape[-1] != network.resolution:
        raise ValueError(
            f"rollouts are at {rollouts.frames.shape[-1]} px, the {network.name} network needs "
            f"{network.resolution}"
        )
    generator = torch.Generator().manual_seed(config.seed)
    order = torch.randperm(rollouts.episodes, generator=generator)
    train_set, val_set, judged_set, n_val = split_rollouts(rollouts, order, config)
    per_episode = rollouts.actions.shape[1]
    action_dim = rollouts.actions.shape[-1]
    model = _fresh_model(network, action_dim, train_set, per_episode, config, init)
    optimiser = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    logs: list[EpochLog] = []
    selection: list[dict] = []  # the validated checkpoints: epoch and score
    best: dict | None = None  # the best of them: {"epoch", "score", "model"}
    candidates: list[dict] = []  # the candidate phase: seed and score of each
    plateau: dict | None = None  # the plateau check's record once it ran
    first_epoch = 0
    if resume:
        if state_path is None:
            raise ResumeError("resume needs the training state's path")
        state = load_state_file(state_path, fingerprint or {})
        model.load_state_dict(state["model"])
        optimiser.load_state_dict(state["optimiser"])
        generator.set_state(state["rng"]["generator"])
        torch.set_rng_state(state["rng"]["torch"])
        logs = [EpochLog(**entry) for entry in state["logs"]]
        selection = state.get("selection", [])
        best = state.get("best")
        candidates = state.get("candidates", [])
        plateau = state.get("plateau")
        first_epoch = int(state["epoch"])
        log(f"train: resumed after epoch {first_epoch} of {config.epochs} from {state_path}")
        for entry in logs:
            if progress is not None:
                progress(entry)
    elif config.candidates > 1 and n_val:
        warm = min(config.candidate_epochs, config.epochs)
        kept = None
        for index in range(config.candidates):
            seed = candidate_seed(config.seed, index)
            if index:  # candidate 0 is the run as it would be without candidates
                torch.manual_seed(seed)
                generator = torch.Generator().manual_seed(seed)
                model = _fresh_model(network, action_dim, train_set, per_episode, config, init)
                optimiser = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
            own_logs = [
                _train_epoch(model, optimiser, generator, train_set, config, e)
                for e in range(warm)
            ]
            score = checkpoint_score(model, train_set, judged_set, config)
            score["loss"] = own_logs[-1].loss
            rank = score["margin"] if config.candidate_score == "verdict" else score["loss"]
            candidates.append({"seed": seed, "epochs": warm, **score})
            log(
                f"train: candidate {index + 1}/{config.candidates} (seed {seed}) after {warm} "
                f"epochs: open-loop latent RMSE h{config.validation_horizon} "
                f"{score['latent_rmse']:.3f}, training loss {score['loss']:.1f}"
            )
            if kept is None or rank < kept["score"]:
                kept = {
                    "score": rank,
                    "model": model,
                    "optimiser": optimiser,
                    "generator": generator,
                    "torch": torch.get_rng_state(),
                    "logs": own_logs,
                    "index": index,
                }
        model, optimiser, generator = kept["model"], kept["optimiser"], kept["generator"]
        torch.set_rng_state(kept["torch"])
        logs = kept["logs"]
        for entry in logs:
            if progress is not None:
                progress(entry)
        first_epoch = warm
        log(
            f"train: kept candidate {kept['index'] + 1} (seed {candidates[kept['index']]['seed']})"
        )
    last_epoch = first_epoch if plateau is not None and plateau["stuck"] else config.epochs
    for epoch in range(first_epoch, last_epoch):  # a resumed stopped run trains no further
        entry = _train_epoch(model, optimiser, generator, train_set, config, epoch)
        logs.append(entry)
        if n_val and config.selects_at(epoch + 1):
            score = checkpoint_score(model, train_set, judged_set, config)
            selection.append({"epoch": epoch + 1, **score})
            if best is None or score["margin"] < best["score"]:
                best = {
                    "epoch": epoch + 1,
                    "score": score["margin"],
                    "model": {k: v.detach().clone() for k, v in model.state_dict().items()},
                }
            log(
                f"train: epoch {epoch + 1} open-loop latent RMSE h{config.validation_horizon} "
                f"{score['latent_rmse']:.3f}, image MAE {score['image_mae']:.4f}: verdict margin "
                f"{score['margin']:.2f} (best {best['score']:.2f} at epoch {best['epoch']}; <= 1 "
                "is fit)"
            )
        if config.plateau_check and epoch + 1 == config.plateau_check:
            plateau = plateau_stuck(
                [e.reconstruction for e in logs], config.plateau_check, config.plateau_drop
            )
            log(
                f"train: plateau check after epoch {epoch + 1}: {plateau_summary(plateau)}"
                + (": stuck on a plateau, the run stops here" if plateau["stuck"] else "")
            )
        if state_path is not None:
            save_state(
                state_path,
                {
                    "epoch": epoch + 1,
                    "model": model.state_dict(),
                    "optimiser": optimiser.state_dict(),
                    "rng": _rng_states(generator),
                    "logs": [dataclasses.asdict(e) for e in logs],
                    "selection": selection,
                    "best": best,
                    "candidates": candidates,
                    "plateau": plateau,
                    "fingerprint": fingerprint or {},
                },
            )
        if progress is not None:
            progress(entry)
        if plateau is not None and plateau["stuck"]:
            break
    if best is not None:
        model.load_state_dict(best["model"])
    model.eval()
    finalise_normalisation(model, train_set)
    validation = validate(model, train_set, val_set, config) if n_val else {}
    if n_val:
        validation["verdict_set"] = verdict_record(
            validate(model, train_set, judged_set, config, decisions=True), n_val
        )
    if selection:
        validation["selection"] = {
            "every": config.select_every,
            "from_epoch": next(e["epoch"] for e in selection),
            "chosen_epoch": best["epoch"],
            "checkpoints": selection,
        }
    if candidates:
        validation["candidates"] = candidates
    if plateau is not None and n_val:
        validation["plateau_check"] = plateau
    return model, logs, validation


def split_rollouts(
    rollouts: Rollouts, order: torch.Tensor, config: TrainConfig
) -> tuple[Rollouts, Rollouts, Rollouts, int]:
    """``train``'s sets from its episode ``order`` (the first ``randperm`` of its seeded
    generator): training, held-out and verdict rollouts, and the number held out."""
    n_val = min(config.validation_episodes, max(0, rollouts.episodes - 2))
    train_set, val_set = rollouts.subset(order[n_val:]), rollouts.subset(order[:n_val])
    return train_set, val_set, rollouts.subset(verdict_order(order, n_val, config)), n_val


def training_verdict_set(rollouts: Rollouts, config: TrainConfig) -> tuple[Rollouts, Rollouts]:
    """The training set and verdict set a ``train`` run with ``config`` (its seed) had on
    ``rollouts`` (``dlgpd judge --verdict-set`` re-judges a model on them)."""
    order = torch.randperm(rollouts.episodes, generator=torch.Generator().manual_seed(config.seed))
    train_set, _, judged_set, _ = split_rollouts(rollouts, order, config)
    return train_set, judged_set


def verdict_order(order: torch.Tensor, n_val: int, config: TrainConfig) -> torch.Tensor:
    """The episodes the fitness verdict judges (indices into the rollouts, in ``order``): the
    ``n_val`` held-out ones, then training episodes after the first ``validation_evidence``
    (the validation's GP evidence), up to ``verdict_episodes`` in all (``fitness``'s docstring
    says why the held-out episodes alone are not enough)."""
    if not n_val:
        return order[:0]
    skip = n_val + config.validation_evidence
    extra = max(0, config.verdict_episodes - n_val)
    return torch.cat([order[:n_val], order[skip : skip + extra]])


JUDGED_KEYS = (
    "episodes",
    "evidence_rollouts",
    "horizon",
    "latent_rmse",
    "image_mae",
    "reward_rmse_open_loop",
    "reward_std",
)


def judged_numbers(validation: dict) -> dict:
    """What a verdict is judged from, of a ``validate`` run (``fitness.judge_record``'s input):
    the verdict set's record and every ``dlgpd judge`` judgement keep these."""
    decided = {k: validation[k] for k in DECISION_KEYS if k in validation}  # decisions=True
    return {k: validation[k] for k in JUDGED_KEYS} | decided


def verdict_record(validation: dict, held_out: int) -> dict:
    """What ``validation["verdict_set"]`` keeps of a ``validate`` run on the verdict set."""
    return judged_numbers(validation) | {"held_out": held_out}


@torch.no_grad()
def checkpoint_score(
    model: DLGPDModel, train_set: Rollouts, judged_set: Rollouts, config: TrainConfig
) -> dict:
    """The selection score of the weights as they are now: the verdict set's open-loop
    latent RMSE and image MAE at the validation horizon (the numbers the fitness verdict
    judges) and their ``margin`` (``fitness.margin``, lower is better). Leaves the model in
    training mode; draws no random numbers, so a run with selection trains exactly as one
    without."""
    model.eval()
    finalise_normalisation(model, train_set)
    v = validate(model, train_set, judged_set, config)
    model.train()
    latent, image = v["latent_rmse"][-1], v["image_mae"][-1]
    return {"latent_rmse": latent, "image_mae": image, "margin": margin(latent, image)}


TERMS = (
    "loss",
    "reconstruction",
    "entropy",
    "transition_mll",
    "reward_mll",
    "snr",
    "multistep",
    "predict",
)


@torch.no_grad()
def finalise_normalisation(model: DLGPDModel, rollouts: Rollouts) -> None:
    """Fixed latent statistics from the encoder means of the whole training set (paper 2.2)."""
    model.latent_mean.zero_()
    model.latent_std.fill_(1.0)
    s, _, s2, _ = encode_rollouts(model, rollouts)
    both = torch.cat([s, s2])
    model.latent_mean.copy_(both.mean(0))
    model.latent_std.copy_(both.std(0).clamp_min(1e-6))


START_POINTS = 3  # open-loop predictions per validation episode


@torch.no_grad()
def validate(
    model: DLGPDModel,
    train_set: Rollouts,
    val_set: Rollouts,
    config: TrainConfig,
    decisions: bool = False,
) -> dict:
    """Open-loop multi-step prediction on held-out episodes, conditioned on training evidence.

    From the encoder mean of a validation episode's observation at each of ``START_POINTS``
    evenly spaced steps (the first, the last that leaves a full horizon, and between), the
    transition GP mean is rolled forward with the recorded actions; errors are measured
    against the encoder means of the true observations (normalised latent RMSE) and in image
    space (per-pixel binary cross-entropy and mean absolute error of the decoded prediction),
    over all episodes and start points. ``decisions``: also the planner-decision error
    (``decision_error``; the fitness verdict's, not needed for checkpoint selection).
    """
    n_evidence = min(config.validation_evidence, train_set.episodes)
    evidence = build_evidence(model, train_set.subset(list(range(n_evidence))))
    dynamics = Dynamics(model, evidence, dtype=torch.float64)
    obs = val_set.observations(slice(None))
    e, t1 = obs.shape[:2]
    truth = model.encode_mean(obs.reshape(e * t1, *obs.shape[2:])).reshape(e, t1, -1).double()
    horizon = min(config.validation_horizon, t1 - 1)
    starts = sorted({round(x) for x in np.linspace(0, t1 - 1 - horizon, START_POINTS)})

    def along(values: torch.Tensor, offset: int) -> torch.Tensor:
        """``values[:, start + offset]`` for every start point, stacked along the batch."""
        return torch.cat([values[:, start + offset] for start in starts])

    state = along(truth, 0)
    latent_rmse, image_bce, image_mae, reward_rmse = [], [], [], []
    for h in range(1, horizon + 1):
        action = along(val_set.actions, h - 1).double()
        reward_pred = dynamics.reward_of(state, action).double()
        reward_rmse.append(
            float((reward_pred - along(val_set.rewards, h - 1).double()).pow(2).mean().sqrt())
        )
        state = dynamics.step(state, action).double()
        latent_rmse.append(float((state - along(truth, h)).pow(2).mean().sqrt()))
        logits = model.decoder(model.denormalise(state.float()))
        target = along(obs, h)
        image_bce.append(float(F.binary_cross_entropy_with_logits(logits, target)))
        image_mae.append(float((torch.sigmoid(logits) - target).abs().mean()))
    one_step_reward = dynamics.reward_of(
        truth[:, :-1].reshape(-1, model.latent_dim),
        val_set.actions.reshape(-1, model.action_dim).double(),
    )
    reward_err = one_step_reward.double() - val_set.rewards.reshape(-1).double()
    decided = (
        decision_error(dynamics, val_set, truth, horizon) | reward_aliasing(val_set, truth)
        if decisions
        else {}
    )
    return decided | {
        "state_r2": state_decodability(truth, val_set),
        "episodes": e,
        "start_steps": starts,
        "evidence_rollouts": n_evidence,
        "horizon": horizon,
        "latent_rmse": latent_rmse,
        "image_bce": image_bce,
        "image_mae": image_mae,
        "reward_rmse_open_loop": reward_rmse,
        "reward_rmse_one_step": float(reward_err.pow(2).mean().sqrt()),
        "reward_std": float(val_set.rewards.double().std()),
    }


DECISION_KEYS = (
    "decision_error",
    "decision_pairs",
    "decision_segments",
    "return_diff_std",
    "reward_aliasing",
    "alias_pairs",
    "alias_gap_max",
)
DECISION_NEIGHBOURS = 5  # pairs per segment (``decision_error``)
DECISION_POOL = 4  # the start observations are average-pooled by this for the neighbour search


@torch.no_grad()
def decision_error(
    dynamics: Dynamics, val_set: Rollouts, truth: torch.Tensor, horizon: int
) -> dict:
    """How wrong the model is about the choice a planner makes, from recorded data alone.

    A planner compares the predicted returns of action sequences from one state; a model
    can be off in absolute terms (a reward that drifts along a latent that drifts) and still
    rank them, or be close on average and rank them wrongly where it matters. Every window of
    ``horizon`` recorded steps is a segment (all start steps of every episode); its predicted
    return is the reward GP's sum along the transition GP's open-loop mean from the encoded
    start with the recorded actions, its true return the recorded rewards' sum. Each segment
    is paired with its ``DECISION_NEIGHBOURS`` nearest segments of other episodes by start
    observation (pixel distance, model-independent), where different recorded actions led to
    different returns. The error is the RMS, over the pairs, of the predicted return
    difference minus the true one, in units of the true differences' standard deviation:
    0 ranks them as the data does, 1 is as wrong as the differences are large.
    ``truth``: the encoder means of ``val_set``'s observations, ``E x (T+1) x latent``.
    """
    obs = val_set.observations(slice(None))
    e, t1 = obs.shape[:2]
    horizon = min(horizon, t1 - 1)
    starts = range(t1 - horizon)  # every window of `horizon` transitions
    state = torch.cat([truth[:, s] for s in starts]).double()
    predicted = torch.zeros(len(state), dtype=torch.float64)
    actual = torch.zeros(len(state), dtype=torch.float64)
    for h in range(horizon):
        action = torch.cat([val_set.actions[:, s + h] for s in starts]).double()
        predicted += dynamics.reward_of(state, action).double().reshape(-1)
        actual += torch.cat([val_set.rewards[:, s + h] for s in starts]).double()
        state = dynamics.step(state, action).double()
    episode = torch.arange(e).repeat(len(starts))
    image = torch.cat([obs[:, s] for s in starts])
    image = F.avg_pool2d(image, DECISION_POOL).reshape(len(image), -1)
    k = min(DECISION_NEIGHBOURS, len(image) - int((episode == 0).sum()))
    if k < 1:
        return {}
    j = other_episode_neighbours(image, episode, k).reshape(-1)
    i = torch.arange(len(image)).repeat_interleave(k)
    true_diff = actual[i] - actual[j]
    error = (predicted[i] - predicted[j]) - true_diff
    spread = float(true_diff.std())
    return {
        "decision_error": float(error.pow(2).mean().sqrt()) / max(spread, 1e-9),
        "decision_pairs": len(i),
        "decision_segments": len(image),
        "return_diff_std": spread,
    }


def other_episode_neighbours(x: torch.Tensor, episode: torch.Tensor, k: int) -> torch.Tensor:
    """Indices ``N x k`` of each row's ``k`` nearest rows of ``x`` ``N x F`` (Euclidean) among
    those of other episodes (``episode``: ``N`` labels)."""
    neighbours = []
    for rows in torch.arange(len(x)).split(1024):  # bounded memory for large sets
        d = torch.cdist(x[rows], x)
        d[episode[rows][:, None] == episode[None, :]] = float("inf")
        neighbours.append(d.topk(k, largest=False).indices)
    return torch.cat(neighbours)


@torch.no_grad()
def reward_aliasing(val_set: Rollouts, truth: torch.Tensor) -> dict:
    """Does the latent code give one code to observations the task rewards very differently?

    A planner cannot tell apart two states that share a code; where one of them is a start
    (hanging) and the other nearly solved (a position code that crosses itself there), it
    believes it is done and holds still. Each observation with a recorded reward is paired with
    its ``ALIAS_NEIGHBOURS`` nearest encoder means among *other* episodes' observations; a pair
    whose recorded rewards differ by more than ``ALIAS_GAP`` reward spreads is an alias (no
    model of the reward can fit both). ``reward_aliasing``: the fraction of pairs that are;
    ``alias_gap_max``: the largest gap, in reward spreads. Images, rewards and the encoder
    only: no dynamics, no simulator. ``truth``: encoder means ``E x (T+1) x latent``.
    """
    e, t = val_set.rewards.shape
    if e < 2:
        return {}
    z = truth[:, :t].reshape(e * t, -1).double()
    reward = val_set.rewards.reshape(-1).double()
    episode = torch.arange(e).repeat_interleave(t)
    k = min(ALIAS_NEIGHBOURS, len(z) - t)
    j = other_episode_neighbours(z, episode, k)
    gap = (reward[:, None] - reward[j]).abs() / max(float(reward.std()), 1e-9)
    return {
        "reward_aliasing": float((gap > ALIAS_GAP).double().mean()),
        "alias_pairs": int(gap.numel()),
        "alias_gap_max": float(gap.max()),
    }


def state_decodability(latents: torch.Tensor, rollouts: Rollouts, k: int = 10) -> dict:
    """How well the true state can be read from the latent means: for each joint the cosine and
    sine of its position and its velocity (the pendulum's keys: ``cos``, ``sin``,
    ``theta_dot``; with several joints ``cos_j``, ``sin_j``, ``velocity_j``; a slider's cosine
    and sine are of its position in metres, which is fine at a rail's size).

    Leave-one-out k-nearest-neighbour regression; R^2 per quantity (1 = perfectly decodable).
    Uses ground truth from joint_states, for diagnosis only.
    """
    width = rollouts.states.shape[-1]
    states = rollouts.states[:, 1:].reshape(-1, width)
    if torch.isnan(states).any():
        return {}
    joints = width // 2
    x = latents.reshape(-1, latents.shape[-1]).double()
    columns, names = [], []
    for j in range(joints):
        position, velocity = states[:, j], states[:, joints + j]
        columns += [position.cos(), position.sin(), velocity]
        names += (
            ["cos", "sin", "theta_dot"]
            if joints == 1
            else [f"cos_{j}", f"sin_{j}", f"velocity_{j}"]
        )
    y = torch.stack(columns, 1)
    d = torch.cdist(x, x)
    d.fill_diagonal_(float("inf"))
    idx = d.topk(min(k, len(x) - 1), largest=False).indices
    residual = y - y[idx].mean(1)
    r2 = 1 - residual.var(0) / y.var(0).clamp_min(1e-12)
    return {name: float(v) for name, v in zip(names, r2, strict=True)}
