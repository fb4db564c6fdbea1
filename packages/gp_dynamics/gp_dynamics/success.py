"""SOLAR's success model: p(f = 1 | s, a) = sigmoid(-C(s, a)) with a quadratic C (ROS-free).

SOLAR (paper 002, sec. 5.2, app. E) learns the cost of a task without a reward function from
sparse binary labels f (1 = solved) by logistic regression with a quadratic cost C on the latent
state and action. Here ``z = [s, a]`` (normalised latent, action), ``C(z) = -(w . phi(z) + b)``
with ``phi(z)`` every linear and quadratic term of ``z``; fitted by Newton's method (IRLS) with
an L2 penalty on ``w`` and balanced class weights (labels are mostly 0 or mostly 1 depending on
the data), so the fit is deterministic and takes milliseconds.

For planning the reward is ``log p(f = 1 | s, a) = -softplus(C(z))``, the log-probability, not
the probability: far from the solved states the probability is ~0 for every candidate (a flat
objective gives CEM and iLQR nothing to follow), while its log keeps ranking them by how
unlikely success is, and summing logs over a horizon is the log-probability that every step
succeeds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def quadratic_features(z: np.ndarray) -> np.ndarray:
    """``N x n`` -> ``N x (n + n(n+1)/2)``: z and the upper triangle of z z^T."""
    z = np.atleast_2d(np.asarray(z, dtype=np.float64))
    rows, cols = np.triu_indices(z.shape[1])
    return np.concatenate([z, z[:, rows] * z[:, cols]], axis=1)


@dataclass
class SuccessModel:
    """Logistic regression on quadratic features of ``[latent, action]``."""

    latent_dim: int
    action_dim: int
    weights: np.ndarray  # features
    bias: float
    scale: np.ndarray  # feature standardisation used in the fit
    offset: np.ndarray

    def logits(self, latents: np.ndarray, actions: np.ndarray) -> np.ndarray:
        z = np.concatenate([np.atleast_2d(latents), np.atleast_2d(actions)], axis=1)
        if z.shape[1] != self.latent_dim + self.action_dim:
            raise ValueError(
                f"expected latent {self.latent_dim} + action {self.action_dim} values, got "
                f"{z.shape[1]}"
            )
        phi = (quadratic_features(z) - self.offset) / self.scale
        return phi @ self.weights + self.bias

    def probability(self, latents, actions) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-self.logits(latents, actions)))

    def log_probability(self, latents, actions) -> np.ndarray:
        """The planning reward: log p(f = 1 | s, a) = -softplus(-logit)."""
        return -np.logaddexp(0.0, -self.logits(latents, actions))

    def to_dict(self) -> dict:
        return {
            "kind": "logistic-quadratic",
            "latent_dim": self.latent_dim,
            "action_dim": self.action_dim,
            "weights": self.weights.tolist(),
            "bias": float(self.bias),
            "scale": self.scale.tolist(),
            "offset": self.offset.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> SuccessModel:
        if d.get("kind") != "logistic-quadratic":
            raise ValueError(f"unknown success model kind {d.get('kind')!r}")
        return cls(
            int(d["latent_dim"]),
            int(d["action_dim"]),
            np.asarray(d["weights"], dtype=np.float64),
            float(d["bias"]),
            np.asarray(d["scale"], dtype=np.float64),
            np.asarray(d["offset"], dtype=np.float64),
        )


CURVATURE = 1000.0  # default penalty factor of the quadratic terms (see fit_success)


def free_dims(model) -> tuple[int, ...]:
    """The entries of ``z = [latent, action]`` whose quadratic terms among themselves are fitted
    freely (``fit_success``'s ``free``) for ``model`` (a DLGPDModel): with the position-and-
    difference latent (``frame_code`` M) the difference code ``z[M:2M]`` and the action. Their
    quadratic is what says "solved means at rest": a logit linear in the velocity code rewarded
    flying through the top at speed (log p at upright -0.04 at rest, -0.30 at 4 rad/s), and the
    planner overshot. The position code stays a ramp, since it is a curved ring on which a
    quadratic bends back. Stacked-frame models (no frame code): none, as before."""
    m = int(getattr(model.network, "frame_code", 0))
    if not m:
        return ()
    return tuple(range(m, 2 * m + int(model.action_dim)))


def fit_success(
    latents: np.ndarray,
    actions: np.ndarray,
    labels: np.ndarray,
    l2: float = 1e-2,
    iterations: int = 50,
    curvature: float = CURVATURE,
    free: tuple[int, ...] = (),
) -> SuccessModel:
    """Fit p(f = 1 | s, a) to binary ``labels`` (Newton / IRLS, L2 penalty ``l2`` on the
    standardised weights, classes weighted to equal total weight).

    ``curvature`` multiplies the penalty of the quadratic terms (1: SOLAR's plain quadratic
    fit). The labels say where success is, not how the failed states rank among themselves
    (the logistic loss is flat once p ~ 0), and the planner climbs log p through them: a freely
    fitted quadratic bends back along the encoder's curved latent ring, so that hanging scored
    better than 80 deg on the shipped model (log p -2.8 vs -9.5). Penalising the curvature
    keeps the logit close to a linear ramp towards the solved states, which falls monotonically
    from upright to hanging there (``tools/success_probe.py``; the default 1000 is the
    smallest tried that does so on the shipped model: 10 and 30 still bend back). The price: a
    nearly linear logit cannot describe a bounded success region in the middle of the latent
    space (a reacher's target): there use 1, SOLAR's plain fit. ``free``: indices of ``z`` whose
    quadratic terms among themselves keep the plain penalty (``free_dims``: a frame-code
    model's velocity code and action)."""
    latents, actions = np.atleast_2d(latents), np.atleast_2d(actions)
    y = np.asarray(labels, dtype=np.float64).reshape(-1)
    if not (len(latents) == len(actions) == len(y)):
        raise ValueError("latents, actions and labels must have one row per label")
    if set(np.unique(y)) - {0.0, 1.0}:
        raise ValueError("labels must be 0 or 1")
    positives, negatives = int(y.sum()), int(len(y) - y.sum())
    if not positives or not negatives:
        raise ValueError(
            f"need both labels to fit a success model, got {positives} solved and {negatives} "
            "failed (record goal images for the solved side)"
        )
    z = np.concatenate([latents, actions], axis=1).astype(np.float64)
    raw = quadratic_features(z)
    offset, scale = raw.mean(0), raw.std(0)
    scale[scale < 1e-9] = 1.0
    phi = np.concatenate([(raw - offset) / scale, np.ones((len(y), 1))], axis=1)
    sample_weight = np.where(y == 1, len(y) / (2 * positives), len(y) / (2 * negatives))
    if not curvature > 0:
        raise ValueError(f"curvature must be > 0, got {curvature}")
    n = z.shape[1]
    if any(not 0 <= i < n for i in free):
        raise ValueError(f"free entries must index z = [latent, action] of size {n}, got {free}")
    penalty = np.full(phi.shape[1], l2 * len(y))
    rows, cols = np.triu_indices(n)
    bent = ~(np.isin(rows, free) & np.isin(cols, free))  # quadratic terms touching a ramp entry
    penalty[n:-1][bent] *= curvature
    penalty[-1] = 0.0  # the bias is not penalised
    theta = np.zeros(phi.shape[1])
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-(phi @ theta)))
        gradient = phi.T @ (sample_weight * (p - y)) + penalty * theta
        hessian = (phi * (sample_weight * p * (1 - p))[:, None]).T @ phi + np.diag(penalty)
        step = np.linalg.solve(hessian + 1e-9 * np.eye(len(theta)), gradient)
        theta -= step
        if np.max(np.abs(step)) < 1e-8:
            break
    return SuccessModel(
        latents.shape[1], actions.shape[1], theta[:-1], float(theta[-1]), scale, offset
    )


def labelled_latents(
    model, episodes, unlabelled_failed: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(latents, actions, labels) of every labelled frame of ``episodes`` (recording.dataset
    Episodes with ``labels``), encoded by the frozen ``model`` (a DLGPDModel) as the live encoder
    does: frame j's observation is [i_{j-1}, i_j] (the first frame paired with itself), its
    normalised encoder mean the latent, the effort sent after it the action (none after an
    episode's last frame: zero). ``unlabelled_failed``: frames without a label (of bags that
    record labels) count as failed - right for frame-mode labelling, where a person presses
    only while the task is solved."""
    import torch
    from latent_encoder.preprocess import frames_to_tensor

    latents, actions, labels = [], [], []
    with torch.no_grad():
        for e in episodes:
            if e.labels is None:
                continue
            marks = np.where(e.labels < 0, 0, e.labels) if unlabelled_failed else e.labels
            if not (marks >= 0).any():
                continue
            frames = frames_to_tensor(e.frames, model.network.resolution)
            previous = torch.cat([frames[:1], frames[:-1]])
            obs = torch.cat([previous, frames], dim=1)
            marked = np.flatnonzero(marks >= 0)
            latents.append(model.encode_mean(obs[marked]).double().numpy())
            sent = np.concatenate(
                [e.first_action[None], e.actions, np.zeros((1, e.actions.shape[1]))]
            )
            actions.append(sent[marked])
            labels.append(marks[marked].astype(np.float64))
    if not labels:
        raise ValueError("no labelled frame in these episodes (record labeler/sparse_reward)")
    return np.concatenate(latents), np.concatenate(actions), np.concatenate(labels)


def quadratic_form(model: SuccessModel) -> tuple[np.ndarray, np.ndarray, float]:
    """``(Q, q, c)`` with logit(z) = z^T Q z + q . z + c (Q symmetric), z = [latent, action]:
    the fitted weights with the feature standardisation folded in, for planners."""
    n = model.latent_dim + model.action_dim
    w = model.weights / model.scale
    c = model.bias - float(w @ model.offset)
    q = w[:n].copy()
    Q = np.zeros((n, n))
    rows, cols = np.triu_indices(n)
    for weight, i, j in zip(w[n:], rows, cols, strict=True):
        if i == j:
            Q[i, i] += weight
        else:
            Q[i, j] += weight / 2
            Q[j, i] += weight / 2
    return Q, q, c


def load_success_record(path, checkpoint_id: str = "") -> tuple[SuccessModel, dict]:
    """The success model of a success.json (``dlgpd train-reward`` / ``dlgpd improve``) and its
    whole record; ValueError with the reason when it is unusable or belongs to another model
    (``checkpoint_id``: the model planning with it; '' = do not check)."""
    import json
    from pathlib import Path

    try:
        record = json.loads(Path(path).read_text())
        model = SuccessModel.from_dict(record["success_model"])
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ValueError(f"{str(path)!r} is not a usable success.json: {exc}") from None
    owner = str(record.get("model_checkpoint_id", ""))
    if checkpoint_id and owner not in ("", checkpoint_id):
        raise ValueError(f"{path} belongs to model {owner}, not {checkpoint_id}")
    return model, record
