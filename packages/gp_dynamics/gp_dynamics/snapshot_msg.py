"""MeanSnapshot <-> dlgpd_interfaces/DynamicsSnapshot (message classes only, no rclpy)."""

from __future__ import annotations

import json

import numpy as np
import torch
from dlgpd_interfaces.msg import DynamicsSnapshot, GPMeans

from gp_dynamics.posterior import MEAN_CONSTANT, MeanSnapshot


def means_to_msg(s: MeanSnapshot) -> GPMeans:
    g, n, din = s.points.shape
    return GPMeans(
        num_gps=g,
        input_dim=din,
        num_points=n,
        lengthscale=s.lengthscale.double().reshape(-1).numpy(),
        points=s.points.double().reshape(-1).numpy(),
        weights=s.weights.double().reshape(-1).numpy(),
        prior=s.mean,
        constant=[] if s.constant is None else s.constant.double().reshape(-1).tolist(),
    )


def msg_to_means(m: GPMeans) -> MeanSnapshot:
    g, n, din = int(m.num_gps), int(m.num_points), int(m.input_dim)
    sizes = {"lengthscale": g * din, "points": g * n * din, "weights": g * n}
    for name, size in sizes.items():
        if len(getattr(m, name)) != size:
            raise ValueError(f"GPMeans.{name} has {len(getattr(m, name))} values, expected {size}")
    if m.prior == MEAN_CONSTANT and len(m.constant) != g:
        raise ValueError(f"GPMeans.constant has {len(m.constant)} values, expected {g}")

    def tensor(values, *shape):
        return torch.from_numpy(np.asarray(values, dtype=np.float64).reshape(shape).copy())

    return MeanSnapshot(
        lengthscale=tensor(m.lengthscale, g, din),
        points=tensor(m.points, g, n, din),
        weights=tensor(m.weights, g, n),
        mean=m.prior,
        constant=tensor(m.constant, g) if m.prior == MEAN_CONSTANT else None,
    )


def snapshot_msg(version, checkpoint_id: str, posterior: str, latent_dim: int, action_dim: int):
    success = getattr(version, "success", None)
    return DynamicsSnapshot(
        evidence_id=version.evidence_id,
        checkpoint_id=checkpoint_id,
        posterior=posterior,
        latent_dim=latent_dim,
        action_dim=action_dim,
        transition=means_to_msg(version.transition),
        reward=means_to_msg(version.reward),
        reward_source="dense" if success is None else "labels",
        success_model="" if success is None else json.dumps(success.to_dict()),
        value=""
        if getattr(version, "value", None) is None
        else json.dumps(version.value.to_dict()),
    )


def msg_to_success(msg: DynamicsSnapshot):
    """The snapshot's success model (reward_source "labels"), None for "dense"; ValueError for
    anything else or a success model that cannot be read."""
    from gp_dynamics.success import SuccessModel

    if msg.reward_source in ("", "dense"):
        return None
    if msg.reward_source != "labels":
        raise ValueError(f"reward_source must be dense or labels, got {msg.reward_source[:40]!r}")
    try:
        model = SuccessModel.from_dict(json.loads(msg.success_model))
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"success_model is not a usable success model: {exc}") from None
    numbers = np.concatenate([model.weights, model.scale, model.offset, [model.bias]])
    if not np.isfinite(numbers).all() or not (model.scale != 0).all():
        raise ValueError("success_model holds non-finite weights or a zero scale")
    return model


def msg_to_value(msg: DynamicsSnapshot):
    """The snapshot's terminal value, None when it has none; ValueError for one that cannot be
    read or does not fit the snapshot's latent size."""
    from gp_dynamics.value import ValueFunction

    if not msg.value:
        return None
    try:
        value = ValueFunction.from_dict(json.loads(msg.value))
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"value is not a usable terminal value: {exc}") from None
    if value.latent_dim != msg.latent_dim:
        raise ValueError(f"value of latent size {value.latent_dim}, snapshot {msg.latent_dim}")
    return value
