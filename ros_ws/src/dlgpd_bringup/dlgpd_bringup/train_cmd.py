"""`dlgpd train`: bags -> trained model folder with record and plots."""

from __future__ import annotations

import dataclasses
import json
import platform
import shutil
import sys
import time
from pathlib import Path

import torch
from gp_dynamics.data import bag_digest, load_rollouts
from gp_dynamics.evidence import encode_rollouts
from gp_dynamics.training import PRESETS, train
from latent_encoder.networks import CONFIGS


def _progress(total: int):
    from tqdm import tqdm

    bar = tqdm(total=total, unit="epoch", file=sys.stderr, dynamic_ncols=True)

    def update(entry) -> None:
        bar.update(1)
        bar.set_postfix(
            loss=f"{entry.loss:.1f}",
            rec=f"{entry.reconstruction:.1f}",
            trans=f"{entry.transition_mll:.2f}",
            rew=f"{entry.reward_mll:.2f}",
        )

    return update, bar


def plot_losses(logs, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [e.epoch for e in logs]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    axes[0].plot(epochs, [e.loss for e in logs])
    axes[0].set(title="total loss", xlabel="epoch", yscale="log")
    axes[1].plot(epochs, [e.reconstruction for e in logs])
    axes[1].set(title="reconstruction (BCE / transition)", xlabel="epoch", yscale="log")
    axes[2].plot(epochs, [e.transition_mll for e in logs], label="transition MLL")
    axes[2].plot(epochs, [e.reward_mll for e in logs], label="reward MLL")
    axes[2].set(title="GP marginal log-likelihood / point", xlabel="epoch")
    axes[2].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_latents(model, rollouts, path: Path) -> None:
    """Latent means coloured by the true angle and angular velocity (cf. DLGPD fig. 3)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    s, _, _, _ = encode_rollouts(model, rollouts)
    states = rollouts.states[:, 1:-1].reshape(-1, 2).numpy()
    s = s.numpy()
    angle = (states[:, 0] + np.pi) % (2 * np.pi) - np.pi
    fig = plt.figure(figsize=(11, 5))
    for i, (values, name, cmap) in enumerate(
        (
            (angle, "angle [rad]", "twilight"),
            (states[:, 1], "angular velocity [rad/s]", "coolwarm"),
        )
    ):
        ax = fig.add_subplot(1, 2, i + 1, projection="3d" if s.shape[1] >= 3 else None)
        coords = [s[:, j] for j in range(min(3, s.shape[1]))]
        sc = ax.scatter(*coords, c=values, cmap=cmap, s=2)
        ax.set_title(f"latent means coloured by {name}")
        fig.colorbar(sc, ax=ax, shrink=0.7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def command_line(args) -> str:
    """The exact `dlgpd train` command that reproduces this model."""
    parts = [
        "./dlgpd",
        "train",
        "--bags",
        *map(str, args.bags),
        "--out",
        str(args.out),
        "--config",
        args.config,
        "--seed",
        str(args.seed),
    ]
    for flag, value in (
        ("--epochs", args.epochs),
        ("--batch", args.batch),
        ("--lr", args.lr),
        ("--max-rollouts", args.max_rollouts or None),
    ):
        if value is not None:
            parts += [flag, str(value)]
    return " ".join(parts)


def run_training(args) -> None:
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        if not args.force:
            raise FileExistsError(f"{out} exists; pass --force to overwrite it")
        shutil.rmtree(out)
    preset = PRESETS[args.config]
    overrides = {"seed": args.seed}
    if args.epochs is not None:
        overrides["epochs"] = args.epochs
    if args.batch is not None:
        overrides["batch_transitions"] = args.batch
    if args.lr is not None:
        overrides["learning_rate"] = args.lr
    config = dataclasses.replace(preset, **overrides)
    network = CONFIGS[config.network]
    started = time.monotonic()
    rollouts = load_rollouts(args.bags, network.resolution, args.max_rollouts)
    load_seconds = time.monotonic() - started
    print(
        f"train: {rollouts.episodes} episodes / {rollouts.transitions} transitions from "
        f"{args.bags} ({load_seconds:.1f} s to load); recipe {args.config}: {config}",
        file=sys.stderr,
        flush=True,
    )
    update, bar = _progress(config.epochs)
    model, logs, validation = train(rollouts, config, progress=update)
    bar.close()
    seconds = time.monotonic() - started
    record = {
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "command": command_line(args),
        "recipe": args.config,
        "train_config": dataclasses.asdict(config),
        "seed": args.seed,
        "duration_s": seconds,
        "load_s": load_seconds,
        "source_bags": [{"path": str(b), "sha256": bag_digest(b)} for b in args.bags],
        "episodes": rollouts.episodes,
        "transitions": rollouts.transitions,
        "validation": validation,
        "final_epoch": dataclasses.asdict(logs[-1]) if logs else {},
        "machine": {
            "threads": torch.get_num_threads(),
            "python": platform.python_version(),
            "torch": torch.__version__,
        },
    }
    checkpoint = model.save(out, record)
    (out / "losses.json").write_text(json.dumps([dataclasses.asdict(e) for e in logs]))
    plot_losses(logs, out / "losses.png")
    plot_latents(
        model, rollouts.subset(list(range(min(100, rollouts.episodes)))), out / "latents.png"
    )
    val = validation or {}
    print(f"train: done in {seconds / 60:.1f} min, checkpoint {checkpoint} in {out}")
    if val:
        print(
            f"  validation ({val['episodes']} held-out episodes, {val['evidence_rollouts']} "
            f"evidence rollouts): latent RMSE h1 {val['latent_rmse'][0]:.3f} "
            f"h{val['horizon']} {val['latent_rmse'][-1]:.3f}; image MAE h1 "
            f"{val['image_mae'][0]:.4f} h{val['horizon']} {val['image_mae'][-1]:.4f}; "
            f"one-step reward RMSE {val['reward_rmse_one_step']:.3f}"
        )
