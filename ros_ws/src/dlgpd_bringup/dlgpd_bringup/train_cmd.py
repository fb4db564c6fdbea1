"""`dlgpd train`: bags -> trained model folder with record and plots."""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch
from gp_dynamics.data import bag_digest, load_rollouts, unfinished_note
from gp_dynamics.evidence import encode_rollouts
from gp_dynamics.fitness import margin, plateau_summary, verdict
from gp_dynamics.model import load_model
from gp_dynamics.training import PRESETS, STATE_FILE, ResumeError, train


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
            **({"multi": f"{entry.multistep:.3f}"} if entry.multistep else {}),
            **({"pred": f"{entry.predict:.1f}"} if entry.predict else {}),
        )

    return update, bar


def plot_losses(logs, path: Path, selection: dict | None = None) -> None:
    """Loss terms per epoch; with checkpoint selection a fourth panel: the validated
    checkpoints' open-loop latent RMSE, the kept one marked, the verdict's threshold dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from gp_dynamics.fitness import MAX_LATENT_RMSE

    epochs = [e.epoch for e in logs]
    panels = 4 if selection else 3
    fig, axes = plt.subplots(1, panels, figsize=(4.4 * panels, 3.6))
    axes[0].plot(epochs, [e.loss for e in logs])
    axes[0].set(title="total loss", xlabel="epoch", yscale="log")
    axes[1].plot(epochs, [e.reconstruction for e in logs])
    axes[1].set(title="reconstruction (BCE / transition)", xlabel="epoch", yscale="log")
    axes[2].plot(epochs, [e.transition_mll for e in logs], label="transition MLL")
    axes[2].plot(epochs, [e.reward_mll for e in logs], label="reward MLL")
    axes[2].set(title="GP marginal log-likelihood / point", xlabel="epoch")
    axes[2].legend()
    if selection:
        points = selection["checkpoints"]
        axes[3].plot([p["epoch"] for p in points], [p["latent_rmse"] for p in points], "o-")
        kept = next(p for p in points if p["epoch"] == selection["chosen_epoch"])
        axes[3].plot([kept["epoch"]], [kept["latent_rmse"]], "r*", markersize=14, label="kept")
        axes[3].axhline(MAX_LATENT_RMSE, color="k", linestyle="--", label="fitness limit")
        axes[3].set(title="verdict-set open-loop latent RMSE", xlabel="epoch", yscale="log")
        axes[3].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_latents(model, rollouts, path: Path) -> None:
    """Latent means coloured by the true angle and angular velocity (cf. DLGPD fig. 3; of the
    first joint when there are several). A ``frame_code`` model shows its two parts apart: the
    newer frame's code coloured by angle, its change coloured by velocity."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    def principal(points):  # at most three principal directions of a larger space
        if points.shape[1] <= 3:
            return points, False
        centred = points - points.mean(0)
        return centred @ np.linalg.svd(centred, full_matrices=False)[2][:3].T, True

    s, _, _, _ = encode_rollouts(model, rollouts)
    width = rollouts.states.shape[-1]  # joint positions, then velocities
    states = rollouts.states[:, 1:-1].reshape(-1, width).numpy()
    s = s.numpy()
    m = model.network.frame_code
    parts = (s[:, :m], s[:, m:]) if m else (s, s)
    names = ("newer frame's code", "code change") if m else ("latent means", "latent means")
    angle = (states[:, 0] + np.pi) % (2 * np.pi) - np.pi
    fig = plt.figure(figsize=(11, 5.6))
    for i, (values, name, cmap) in enumerate(
        (
            (angle, "angle [rad]", "twilight"),
            (states[:, width // 2], "angular velocity [rad/s]", "coolwarm"),
        )
    ):
        points, projected = principal(parts[i])
        ax = fig.add_subplot(1, 2, i + 1, projection="3d" if points.shape[1] >= 3 else None)
        sc = ax.scatter(*[points[:, j] for j in range(points.shape[1])], c=values, cmap=cmap, s=2)
        ax.set_title(
            f"{names[i]}{' (first 3 principal axes)' if projected else ''}\ncoloured by {name}"
        )
        fig.colorbar(sc, ax=ax, shrink=0.7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# `dlgpd train` flags that override a TrainConfig field: (flag, field)
RECIPE_FLAGS = (
    ("--epochs", "epochs"),
    ("--batch", "batch_transitions"),
    ("--lr", "learning_rate"),
    ("--final-lr", "final_learning_rate"),
    ("--select-every", "select_every"),
    ("--transition-warmup", "transition_warmup"),
    ("--transition-weight", "transition_weight"),
    ("--final-transition-weight", "final_transition_weight"),
    ("--sample-noise", "sample_noise"),
    ("--motion-weight", "motion_weight"),
    ("--initial-std", "initial_std"),
    ("--multistep-weight", "multistep_weight"),
    ("--multistep-horizon", "multistep_horizon"),
    ("--predict-weight", "predict_weight"),
    ("--candidates", "candidates"),
    ("--candidate-epochs", "candidate_epochs"),
    ("--candidate-score", "candidate_score"),
    ("--plateau-check", "plateau_check"),
    ("--plateau-drop", "plateau_drop"),
    ("--frame-code", "frame_code"),
    ("--threads", "threads"),
)


# the flags of `dlgpd train --config d2e` alone (besides --updates), in the order its
# reproducing command lists them
D2E_FLAGS = ("--network", "--prior", "--inducing", "--lag")


def _attribute(flag: str) -> str:
    """argparse's attribute name of ``flag`` (--final-lr -> final_lr)."""
    return flag[2:].replace("-", "_")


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
        *(["--task", args.task] if args.task != "pendulum" else []),
        "--seed",
        str(args.seed),
    ]
    for flag, value in (
        *((flag, getattr(args, _attribute(flag))) for flag, _ in RECIPE_FLAGS),
        ("--latent-dim", args.latent_dim),
        ("--retries", args.retries or None),
        ("--max-rollouts", args.max_rollouts or None),
        ("--window", args.window if args.window != 28 else None),
        ("--init", args.init),
    ):
        if value is not None:
            parts += [flag, str(value)]
    return " ".join(parts)


def _prepare_out(out: Path, args) -> None:
    """A fresh --out folder (or, with --resume, the folder of the run being continued)."""
    if args.resume:
        if not (out / STATE_FILE).is_file():
            raise ResumeError(
                f"nothing to resume in {out} (no {STATE_FILE}); run the same command without "
                "--resume to start"
            )
        return
    if out.exists() and any(out.iterdir()):
        if (out / STATE_FILE).is_file() and not args.force:
            raise FileExistsError(
                f"{out} holds an interrupted run; add --resume to continue it, or --force to "
                "start over"
            )
        if not args.force:
            raise FileExistsError(f"{out} exists; pass --force to overwrite it")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)


# retry k trains seed + k x this, so the retries of runs with seeds 0, 1, 2, ... never meet
RETRY_SEED_STRIDE = 1000

# copied from the kept attempt as they are; its model.json is written with the attempts list
ATTEMPT_FILES = ("model.safetensors", "losses.json", "losses.png", "latents.png")


def run_training(args) -> None:
    """``dlgpd train``: one run, or with ``--retries N`` up to N more seeds while the
    verdict says unfit."""
    if args.retries < 0:
        raise ValueError(f"--retries must be >= 0, got {args.retries}")
    d2e_only = [
        f for f in ("--updates", *D2E_FLAGS) if getattr(args, _attribute(f), None) is not None
    ]
    if args.config == "d2e":
        _train_d2e(args)
        return
    if d2e_only:
        raise ValueError(f"{', '.join(d2e_only)} apply to --config d2e only")
    if args.retries:
        _train_with_retries(args)
    else:
        _train_one(args)


def _train_with_retries(args) -> None:
    """Train seed, seed + RETRY_SEED_STRIDE, ... (each attempt in OUT/attempts/seedS, a finished
    one reused and an interrupted one resumed when the command is repeated with --resume) until
    one is judged fit or the retries are spent; the fit one, or else the best by verdict margin
    (latent, image and - when recorded - reward), is copied to OUT with the list of attempts
    in its model.json."""
    out = Path(args.out)
    if out.exists() and any(out.iterdir()) and not args.resume:
        if not args.force:
            raise FileExistsError(f"{out} exists; pass --force to overwrite it")
        shutil.rmtree(out)
    if args.resume and not (out / "attempts").is_dir():
        raise ResumeError(f"nothing to resume in {out} (no attempts/ folder)")
    attempts = []
    for k in range(args.retries + 1):
        seed = args.seed + RETRY_SEED_STRIDE * k
        folder = out / "attempts" / f"seed{seed}"
        if (folder / "model.json").is_file() and not (folder / STATE_FILE).is_file():
            record = json.loads((folder / "model.json").read_text())
            print(f"train: attempt seed {seed} finished before: reused", file=sys.stderr)
        else:
            resume = bool(args.resume and (folder / STATE_FILE).is_file())
            one = argparse.Namespace(
                **vars(args) | {"out": str(folder), "seed": seed, "retries": 0}
            )
            one.resume, one.force = resume, not resume
            _train_one(one)
            record = json.loads((folder / "model.json").read_text())  # as saved, with its id
        attempts.append((seed, folder, record))
        if record["fitness"]["fit"]:
            break
        left = args.retries - k
        print(
            f"train: attempt seed {seed} judged NOT FIT; "
            + (
                f"retrying with seed {seed + RETRY_SEED_STRIDE} ({left} left)"
                if left
                else "no retries left"
            )
        )
    seed, folder, record = min(
        attempts,
        key=lambda a: (
            not a[2]["fitness"]["fit"],
            margin(
                a[2]["fitness"]["latent_rmse"],
                a[2]["fitness"]["image_mae"],
                a[2]["fitness"].get("reward_rmse"),
                a[2]["fitness"].get("decision_error"),
                a[2]["fitness"].get("reward_aliasing"),
            ),
        ),
    )
    for name in ATTEMPT_FILES:
        if (folder / name).is_file():
            shutil.copy2(folder / name, out / name)
    record["attempts"] = [
        {
            "seed": s,
            "checkpoint_id": r["checkpoint_id"],
            "fit": r["fitness"]["fit"],
            "latent_rmse": r["fitness"]["latent_rmse"],
            "image_mae": r["fitness"]["image_mae"],
            "reward_rmse": r["fitness"].get("reward_rmse"),
            "decision_error": r["fitness"].get("decision_error"),
            "reward_aliasing": r["fitness"].get("reward_aliasing"),
            "minutes": round(r["duration_s"] / 60, 2),
            "stopped_on_plateau": bool(
                ((r.get("validation") or {}).get("plateau_check") or {}).get("stuck")
            ),
        }
        for s, _, r in attempts
    ]
    (out / "model.json").write_text(json.dumps(record, indent=2))
    minutes = sum(r["duration_s"] for _, _, r in attempts) / 60
    print(
        f"train: kept seed {seed} ({record['checkpoint_id']}) of {len(attempts)} attempt(s), "
        f"{minutes:.1f} min in all: {'FIT' if record['fitness']['fit'] else 'NOT FIT'}"
        f" for control; model in {out}"
    )


def _train_one(args) -> None:
    out = Path(args.out)
    _prepare_out(out, args)
    init = load_model(args.init) if args.init else None
    preset = PRESETS[args.config]
    overrides = {"seed": args.seed}
    if init is not None:
        overrides["network"] = init.model.network.name
        overrides["latent_dim"] = init.model.latent_dim
        overrides["frame_code"] = init.model.network.frame_code
        if args.latent_dim not in (None, init.model.latent_dim):
            raise ValueError(
                f"--latent-dim {args.latent_dim} does not fit --init {args.init} "
                f"(latent size {init.model.latent_dim})"
            )
    elif args.latent_dim is not None:
        overrides["latent_dim"] = args.latent_dim
    stacked_only = [
        f
        for f, v in (("--latent-dim", args.latent_dim), ("--motion-weight", args.motion_weight))
        if v
    ]
    if preset.frame_code and args.frame_code is None and init is None and stacked_only:
        raise ValueError(
            f"{' and '.join(stacked_only)} set the stacked-frame encoder, and --config "
            f"{args.config} trains the position-and-difference latent (--frame-code "
            f"{preset.frame_code}, latent size {2 * preset.frame_code}): add --config stacked, "
            "or --frame-code M for a latent of size 2M"
        )
    for flag, field in RECIPE_FLAGS:
        if getattr(args, _attribute(flag)) is not None:
            overrides[field] = getattr(args, _attribute(flag))
    config = dataclasses.replace(preset, **overrides)
    network = config.network_config()
    started = time.monotonic()
    rollouts = load_rollouts(
        args.bags, network.resolution, args.max_rollouts, task=args.task, window=args.window
    )
    load_seconds = time.monotonic() - started
    if not torch.isfinite(rollouts.rewards).all():
        raise ValueError(
            f"{args.bags} hold steps without a reward (a sim with publish_reward false, or "
            "`dlgpd improve` episodes): training learns the reward GP from them; train on "
            "recordings with rewards, and use these bags as evidence under reward labels"
        )
    sources = [{"path": str(b), "sha256": bag_digest(b)} for b in args.bags]
    fingerprint = {
        "train_config": dataclasses.asdict(config),
        "source_bags": sources,
        "window": args.window,
        "max_rollouts": args.max_rollouts,
        "init": init.checkpoint_id if init else "",
    }
    print(
        f"train: {rollouts.episodes} rollouts of {args.window} transitions "
        f"({rollouts.transitions} transitions) cut from {rollouts.source_episodes} episodes of "
        f"{args.bags} (dropped: {rollouts.dropped}; {load_seconds:.1f} s to load); recipe "
        f"{args.config}{f', fine-tuning {args.init} ({init.checkpoint_id})' if init else ''}: "
        f"{config}",
        file=sys.stderr,
        flush=True,
    )
    note = unfinished_note(rollouts)
    if note:
        print(f"train: WARNING: {note}", file=sys.stderr, flush=True)
    update, bar = _progress(config.epochs)
    model, logs, validation = train(
        rollouts,
        config,
        progress=update,
        log=lambda text: print(text, file=sys.stderr, flush=True),
        init=init.model if init else None,
        state_path=out / STATE_FILE,
        resume=args.resume,
        fingerprint=fingerprint,
    )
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
        "task": args.task,
        "source_bags": sources,
        "episodes": rollouts.episodes,
        "source_episodes": rollouts.source_episodes,
        "window": args.window,
        "dropped": rollouts.dropped,
        "transitions": rollouts.transitions,
        "init": {"model": str(args.init), "checkpoint_id": init.checkpoint_id} if init else None,
        "resumed": bool(args.resume),
        "validation": validation,
        "fitness": verdict(validation).as_dict(),
        "final_epoch": dataclasses.asdict(logs[-1]) if logs else {},
        "machine": {
            "threads": torch.get_num_threads(),
            "python": platform.python_version(),
            "torch": torch.__version__,
        },
    }
    checkpoint = model.save(out, record)
    (out / STATE_FILE).unlink(missing_ok=True)  # the run is complete: nothing left to resume
    (out / "losses.json").write_text(json.dumps([dataclasses.asdict(e) for e in logs]))
    plot_losses(logs, out / "losses.png", (validation or {}).get("selection"))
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
        judged = val.get("verdict_set")
        if judged:
            print(
                f"  verdict set ({judged['episodes']} episodes outside the GP evidence: the "
                f"{judged['held_out']} held-out and {judged['episodes'] - judged['held_out']} "
                f"training episodes): latent RMSE h{judged['horizon']} "
                f"{judged['latent_rmse'][-1]:.3f}, image MAE {judged['image_mae'][-1]:.4f}"
            )
        for c in val.get("candidates", []):
            print(
                f"  candidate seed {c['seed']} after {c['epochs']} epochs: open-loop latent "
                f"RMSE {c['latent_rmse']:.3f}"
            )
        chosen = val.get("selection")
        if chosen:
            print(
                f"  checkpoint of epoch {chosen['chosen_epoch']} kept: the best verdict margin "
                f"(held-out latent RMSE and image MAE over their limits) of "
                f"{len(chosen['checkpoints'])} validated every "
                f"{chosen['every']} epochs from epoch {chosen['from_epoch']}"
            )
        plateau = val.get("plateau_check")
        if plateau:
            print(
                f"  plateau check after epoch {plateau['epoch']}: {plateau_summary(plateau)}: "
                + (f"stuck, stopped after {len(logs)} epochs" if plateau["stuck"] else "passed")
            )
    judged = verdict(validation)
    print(f"train: model judged {judged.summary()}")
    print(f"  (rule: {judged.rule})")


D2E_DEFAULT_UPDATES = 1000


def _train_d2e(args) -> None:
    """``dlgpd train --config d2e``: the D2E world model (iGMM-VAE + recurrent GP) trained
    offline on the bags; model folder with record, losses.png and components.png."""
    from gp_dynamics import d2e
    from gp_dynamics.rgp import RGPConfig

    shared = {
        "--lr": "learning_rate",
        "--transition-weight": "transition_weight",
        "--initial-std": "initial_std",
        "--motion-weight": "motion_weight",
        "--multistep-weight": "multistep_weight",
        "--multistep-horizon": "multistep_horizon",
    }
    refused = [
        flag
        for flag, _ in RECIPE_FLAGS
        if flag not in shared and getattr(args, _attribute(flag)) is not None
    ]
    refused += [f for f, v in (("--retries", args.retries), ("--init", args.init)) if v]
    if args.resume:
        refused.append("--resume")
    if refused:
        raise ValueError(f"{', '.join(refused)} apply to the DLGPD recipes, not --config d2e")
    updates = args.updates if args.updates is not None else D2E_DEFAULT_UPDATES
    if updates < 1:
        raise ValueError(f"--updates must be >= 1, got {updates}")
    out = Path(args.out)
    _prepare_out(out, args)
    network = d2e.D2E_NETWORKS[args.network or "paper"]
    if args.latent_dim is not None:
        network = dataclasses.replace(network, latent_dim=args.latent_dim)
    overrides = {
        field: getattr(args, _attribute(flag))
        for flag, field in shared.items()
        if getattr(args, _attribute(flag)) is not None
    }
    rgp = {
        field: value
        for field, value in (("inducing", args.inducing), ("lag", args.lag))
        if value is not None
    }
    if rgp:
        overrides["rgp"] = RGPConfig(**rgp)
    config = d2e.D2EConfig(prior=args.prior or "igmm", **overrides)
    started = time.monotonic()
    rollouts = load_rollouts(
        args.bags, network.resolution, args.max_rollouts, task=args.task, window=args.window
    )
    load_seconds = time.monotonic() - started
    if not torch.isfinite(rollouts.rewards).all():
        raise ValueError(f"{args.bags} hold steps without a reward; d2e learns a reward GP")
    print(
        f"train: d2e, {rollouts.episodes} rollouts ({rollouts.transitions} transitions) of "
        f"{args.bags}; {updates} updates; {config}",
        file=sys.stderr,
        flush=True,
    )
    note = unfinished_note(rollouts)
    if note:
        print(f"train: WARNING: {note}", file=sys.stderr, flush=True)
    from tqdm import tqdm

    bar = tqdm(total=updates, unit="update", file=sys.stderr, dynamic_ncols=True)

    def progress(k, parts) -> None:
        bar.update(1)
        if k % 10 == 0:
            bar.set_postfix(loss=f"{parts['loss']:.1f}", rec=f"{parts['reconstruction']:.1f}")

    held_out = max(1, min(10, rollouts.episodes // 5))
    model, logs, validations = d2e.train(
        rollouts,
        network,
        config,
        updates,
        seed=args.seed,
        validation_episodes=held_out,
        progress=progress,
    )
    bar.close()
    seconds = time.monotonic() - started
    cli = command_line(args).replace(" --config d2e", f" --config d2e --updates {updates}")
    for flag in D2E_FLAGS:
        value = getattr(args, _attribute(flag))
        if value:
            cli += f" {flag} {value}"
    record = {
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "command": cli,
        "recipe": "d2e",
        "seed": args.seed,
        "updates": updates,
        "duration_s": seconds,
        "load_s": load_seconds,
        "task": args.task,
        "source_bags": [{"path": str(b), "sha256": bag_digest(b)} for b in args.bags],
        "episodes": rollouts.episodes,
        "transitions": rollouts.transitions,
        "validation": validations[-1],
        "validations": validations,
        "machine": {"threads": torch.get_num_threads(), "torch": torch.__version__},
    }
    checkpoint = d2e.save_model(model, out, record)
    (out / "losses.json").write_text(json.dumps(logs))
    plot_d2e(logs, validations, out / "losses.png", out / "components.png")
    last = validations[-1]
    print(f"train: d2e done in {seconds / 60:.1f} min, checkpoint {checkpoint} in {out}")
    print(
        f"  validation ({last['episodes']} held-out episodes, open loop from each of their "
        f"first {last['starts']} steps): latent RMSE h1 {last['latent_rmse'][0]:.3f} h{last['horizon']} "
        f"{last['latent_rmse'][-1]:.3f} (units of the latents' spread); image MAE "
        f"h{last['horizon']} {last['image_mae'][-1]:.4f}"
        + (
            f"; {last['used_components']} mixture components used"
            if "used_components" in last
            else ""
        )
    )
    print(
        "  (next: dlgpd train-policy, evaluate --method policy|cem, d2e, control --method policy)"
    )


def plot_d2e(logs: list[dict], validations: list[dict], losses: Path, components: Path) -> None:
    """Loss terms per update and the validation curve; the mixture components' shares."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = list(range(1, len(logs) + 1))
    fig, axes = plt.subplots(1, 3, figsize=(13.2, 3.6))
    axes[0].plot(steps, [p["reconstruction"] for p in logs], label="reconstruction")
    axes[0].plot(steps, [p["kl"] for p in logs], label="KL terms")
    axes[0].set(title="iGMM-VAE per observation", xlabel="update", yscale="log")
    axes[0].legend()
    elbos = [(p["transition_elbo"], p["reward_elbo"]) for p in logs]
    axes[1].plot(steps, [t for t, _ in elbos], label="transition")
    axes[1].plot(steps, [r for _, r in elbos], label="reward")
    later = [v for pair in elbos[len(elbos) // 10 :] for v in pair]  # past the first 10 %
    if later:
        low, high = min(later), max(later)
        pad = 0.1 * (high - low) + 1e-3
        axes[1].set_ylim(low - pad, high + pad)
    axes[1].set(title="RGP ELBO per transition (first 10 % cut)", xlabel="update")
    axes[1].legend()
    axes[2].plot(
        [v["update"] for v in validations],
        [v["latent_rmse"][-1] for v in validations],
        "o-",
        label="held out, h10 from every step",
    )
    multistep = np.sqrt([p.get("multistep", 0.0) for p in logs])
    if multistep.any():  # the open-loop training term (--multistep-weight), 10-update means
        k = min(10, len(multistep))
        smooth = np.convolve(multistep, np.ones(k) / k, mode="valid")
        axes[2].plot(steps[k - 1 :], smooth, label="training chunks (--multistep-horizon)")
    axes[2].set(title="open-loop latent RMSE", xlabel="update", ylabel="latent spreads")
    axes[2].legend()
    fig.tight_layout()
    fig.savefig(losses, dpi=110)
    plt.close(fig)
    share = validations[-1].get("component_share")
    if share:
        fig, ax = plt.subplots(figsize=(5.5, 3.4))
        ax.bar(range(1, len(share) + 1), share)
        ax.axhline(0.01, color="k", linestyle="--", label="1 %: counted as used")
        ax.set(
            title=f"mixture components: {validations[-1]['used_components']} used",
            xlabel="component (stick order)",
            ylabel="mean responsibility",
        )
        ax.legend()
        fig.tight_layout()
        fig.savefig(components, dpi=110)
        plt.close(fig)
