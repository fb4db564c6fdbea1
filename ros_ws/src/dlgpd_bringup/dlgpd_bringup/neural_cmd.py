"""`dlgpd train-neural`: the neural-dynamics baseline on a model's frozen encoder.

Trains ``gp_dynamics.neural``'s latent MLP ensemble (transition and reward) on the encoder
means of the given bags and writes it with its provenance; ``dlgpd evaluate --neural PATH``
fine-tunes it on the evidence rollouts and plans on it with the same CEM as the GP model.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path

import torch
from gp_dynamics.data import bag_digest, load_rollouts
from gp_dynamics.evidence import encode_rollouts
from gp_dynamics.model import load_model
from gp_dynamics.neural import NeuralConfig, save_ensemble, train_ensemble, transition_data

from sim_bridge.tasks import task_of_record


def run_train_neural(args: argparse.Namespace) -> int:
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    loaded = load_model(args.model)
    model = loaded.model
    task = task_of_record(loaded.record).name
    rollouts = load_rollouts(args.bags, model.network.resolution, args.max_rollouts, task=task)
    config = dataclasses.replace(
        NeuralConfig(),
        **{
            k: getattr(args, k)
            for k in ("epochs", "members", "seed")
            if getattr(args, k) is not None
        },
    )
    x, y = transition_data(*encode_rollouts(model, rollouts))
    print(
        f"train-neural: {x.shape[0]} transitions of {rollouts.episodes} rollouts from "
        f"{[str(b) for b in args.bags]}, encoder {loaded.checkpoint_id}; {config}",
        flush=True,
    )
    net, record = train_ensemble(x, y, config, log=lambda m: print(m, flush=True))
    record |= {
        "checkpoint_id": loaded.checkpoint_id,
        "model": str(args.model),
        "task": task,
        "bags": [{"path": str(b), "sha256": bag_digest(b)} for b in args.bags],
        "rollouts": rollouts.episodes,
    }
    out = Path(args.out)
    save_ensemble(out, net, record)
    print(
        f"train-neural: held-out one-step MSE {record['held_out_mse']:.4f} (standardised, best "
        f"epoch {record['best_epoch']}) in {record['seconds']:.1f} s; wrote {out} and "
        f"{out.with_suffix('.json')}"
    )
    return 0
