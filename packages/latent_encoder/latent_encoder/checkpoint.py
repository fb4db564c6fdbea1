"""Reading a DLGPD model folder safely: ``model.json`` + ``model.safetensors`` (no pickle).

The encoder node needs only the encoder and the latent normalisation, so it reads them here
without building the GP models; gp_dynamics builds the full model on the same checks.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file

from latent_encoder.networks import Encoder, NetworkConfig

WEIGHTS = "model.safetensors"
RECORD = "model.json"
FORMAT = "dlgpd-model/1"


class CheckpointError(RuntimeError):
    """A model folder that is missing, corrupted or does not match this code."""


def read_checkpoint(folder: str | Path) -> tuple[dict, dict[str, torch.Tensor]]:
    """(record, tensors) of a model folder whose weights match the record's checkpoint id."""
    folder = Path(folder)
    return read_hashed(
        folder / WEIGHTS,
        folder / RECORD,
        FORMAT,
        "checkpoint_id",
        f"train a model with `dlgpd train --out {folder}`",
        name=folder,
    )


def write_checkpoint(folder: str | Path, module: torch.nn.Module, record: dict) -> str:
    """Write ``module``'s tensors to ``folder/model.safetensors`` and ``record`` (with the format
    and the checkpoint id, the first 16 hex digits of the file's sha256, first) to
    ``folder/model.json``; returns the checkpoint id."""
    from safetensors.torch import save_file

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous().clone() for k, v in module.state_dict().items()}
    save_file(tensors, str(folder / WEIGHTS), metadata={"format": FORMAT})
    digest = hashlib.sha256((folder / WEIGHTS).read_bytes()).hexdigest()[:16]
    full = {"format": FORMAT, "checkpoint_id": digest} | record
    (folder / RECORD).write_text(json.dumps(full, indent=2))
    return digest


def read_hashed(
    weights: Path,
    record_path: Path,
    fmt: str,
    id_key: str,
    hint: str,
    error: type[Exception] = CheckpointError,
    name: str | Path | None = None,
) -> tuple[dict, dict[str, torch.Tensor]]:
    """(record, tensors) of a safetensors file and its JSON record: both present (else
    ``error`` with ``hint``), the record of format ``fmt``, and the first 16 hex digits of the
    file's sha256 equal to the record's ``id_key``. ``name``: what the format error names."""
    for path in (weights, record_path):
        if not path.is_file():
            raise error(f"{path} is missing; {hint}")
    try:
        record = json.loads(record_path.read_text())
    except json.JSONDecodeError as exc:
        raise error(f"{record_path} is not valid JSON: {exc}") from None
    if record.get("format") != fmt:
        raise error(
            f"{name or weights} has format {record.get('format')!r}, this code reads {fmt!r}"
        )
    digest = hashlib.sha256(weights.read_bytes()).hexdigest()[:16]
    if digest != record.get(id_key):
        raise error(
            f"{weights} does not match its record (hash {digest}, expected "
            f"{record.get(id_key)}): the file is corrupted or was replaced"
        )
    try:
        tensors = load_file(str(weights))
    except Exception as exc:  # noqa: BLE001 (safetensors raises several types)
        raise error(f"{weights} cannot be read: {exc}") from None
    return record, tensors


def load_state(module: torch.nn.Module, tensors: dict[str, torch.Tensor], what: str) -> None:
    """Load exactly the module's tensors, with a clear error when the architecture differs."""
    expected = module.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    wrong = sorted(
        k for k in set(expected) & set(tensors) if expected[k].shape != tensors[k].shape
    )
    if missing or unexpected or wrong:
        raise CheckpointError(
            f"{what}: missing {missing[:3]}, unexpected {unexpected[:3]}, wrong shape {wrong[:3]}"
        )
    module.load_state_dict(tensors)


@dataclass
class LoadedEncoder:
    """The encoder of a checkpoint and the statistics that normalise its means."""

    encoder: Encoder
    latent_mean: torch.Tensor
    latent_std: torch.Tensor
    network: NetworkConfig
    checkpoint_id: str

    @torch.no_grad()
    def encode(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Observations ``B x 6 x R x R`` -> normalised mean and std ``B x D``."""
        mean, std = self.encoder(obs)
        return (mean - self.latent_mean) / self.latent_std, std / self.latent_std


def load_encoder(folder: str | Path) -> LoadedEncoder:
    record, tensors = read_checkpoint(folder)
    network = NetworkConfig.from_dict(record["network"])
    encoder = Encoder(network)
    prefix = "encoder."
    own = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
    load_state(encoder, own, f"{folder} does not fit the {network.name} encoder")
    for key in ("latent_mean", "latent_std"):
        if key not in tensors or tensors[key].shape != (network.latent_dim,):
            raise CheckpointError(f"{folder} has no usable {key}")
    encoder.eval()
    return LoadedEncoder(
        encoder,
        tensors["latent_mean"],
        tensors["latent_std"],
        network,
        record["checkpoint_id"],
    )
