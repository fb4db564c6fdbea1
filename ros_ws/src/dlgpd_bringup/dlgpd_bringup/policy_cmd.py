"""`dlgpd train-policy`: a latent actor-critic learned in imagination on a model's GPs.

Conditions the model's GPs on evidence rollouts exactly as ``dlgpd evaluate`` does (the same
draw, posterior and inducing points), then trains ``planner.actor`` on imagined rollouts from
the evidence's encoded states and writes the policy with its provenance and learning curve;
``dlgpd evaluate --method policy --policy PATH`` and the planner's ``policy_file`` run it.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

import torch
from gp_dynamics.data import bag_digest, load_rollouts, select_rollouts
from gp_dynamics.evidence import build_evidence
from gp_dynamics.fitness import unfit_warning
from gp_dynamics.model import load_model, mean_snapshots
from gp_dynamics.posterior import FusedMean
from gp_dynamics.store import GPDynamicsConfig

from planner.actor import (
    ActorConfig,
    PolicyError,
    TrainedPolicy,
    load_trained,
    save_policy,
    train_policy,
)
from sim_bridge.tasks import task_of_record


def _plot(path: Path, history: list[dict], steps: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot([h["update"] for h in history], [h["imagined_return"] for h in history], "o-")
    ax.set_xlabel("actor-critic update")
    ax.set_ylabel(f"imagined return of {steps} model steps\n(deterministic actor)")
    ax.set_title(path.stem)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def progress(update: int, point: dict) -> None:
    """Print one learning-curve point of ``train_policy``."""
    print(
        f"  update {update:5d}: imagined return {point['imagined_return']:9.2f}, critic "
        f"loss {point['critic_loss']:.4f}, entropy {point['entropy']:6.2f} "
        f"({point['seconds']:.0f} s)",
        flush=True,
    )


def actor_config(args: argparse.Namespace) -> ActorConfig:
    """The actor-critic settings: the defaults with the options given on the command line."""
    return dataclasses.replace(
        ActorConfig(),
        **{
            k: getattr(args, k)
            for k in ("updates", "horizon", "gamma", "temperature", "seed")
            if getattr(args, k) is not None
        },
    )


def initial_policy(
    args: argparse.Namespace, checkpoint_id: str, command: str = "train-policy"
) -> TrainedPolicy | None:
    """``--init-policy``'s actor and critic to continue (None without it), checked to act in
    the latent space of model ``checkpoint_id``; a clear exit when it cannot be used."""
    if not args.init_policy:
        return None
    try:
        return load_trained(args.init_policy, checkpoint_id)
    except PolicyError as exc:
        raise SystemExit(f"{command}: --init-policy: {exc}") from None


def run_train_policy(args: argparse.Namespace) -> int:
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    loaded = load_model(args.model)
    warning = unfit_warning(loaded.record, args.model)
    if warning:
        print(f"train-policy: {warning}", flush=True)
    init = initial_policy(args, loaded.checkpoint_id)  # checked before the evidence is built
    model = loaded.model
    task = task_of_record(loaded.record)
    inducing = args.inducing_points or GPDynamicsConfig.inducing_points
    pool = load_rollouts(args.evidence, model.network.resolution, task=task.name)
    chosen = select_rollouts(pool, args.max_rollouts, args.evidence_seed)
    evidence = build_evidence(model, chosen, checkpoint_id=loaded.checkpoint_id)
    snapshots = mean_snapshots(model, evidence, args.posterior, inducing)
    if args.success_model:
        from gp_dynamics.labelled import LabelledMean
        from gp_dynamics.success import load_success_record

        success, _ = load_success_record(args.success_model, loaded.checkpoint_id)
        step = LabelledMean(*snapshots, success)
    else:
        step = FusedMean(*snapshots)
    config = actor_config(args)
    bound = task.action_bound
    k = model.action_dim
    out = Path(args.out or Path(args.model) / "policy").with_suffix(".safetensors")
    print(
        f"train-policy: model {args.model} ({loaded.checkpoint_id}), evidence "
        f"{evidence.rollouts} rollouts / {evidence.transitions} transitions (id "
        f"{evidence.evidence_id}), {args.posterior} posterior, reward "
        f"{'labels: ' + str(args.success_model) if args.success_model else 'dense (reward GP)'}"
        f"; {config}",
        flush=True,
    )
    started = time.monotonic()

    trained = train_policy(
        step,
        evidence.states,
        [-bound] * k,
        [bound] * k,
        config,
        progress=progress,
        init=init,
    )
    record = save_policy(
        out,
        trained,
        {
            "checkpoint_id": loaded.checkpoint_id,
            "model": str(args.model),
            "task": task.name,
            "config": dataclasses.asdict(config),
            "evidence": {
                "bags": [{"path": str(b), "sha256": bag_digest(b)} for b in args.evidence],
                "rollouts": evidence.rollouts,
                "evidence_seed": args.evidence_seed,
                "evidence_id": evidence.evidence_id,
            },
            "posterior": args.posterior,
            "inducing_points": inducing if args.posterior == "sparse" else None,
            "reward": "labels" if args.success_model else "dense",
            "success_model": str(args.success_model) if args.success_model else None,
        },
    )
    _plot(out.with_suffix(".png"), trained.history, config.eval_steps)
    print(
        f"train-policy: {config.updates} updates in {time.monotonic() - started:.1f} s, "
        f"imagined return {trained.history[0]['imagined_return']:.2f} -> "
        f"{trained.history[-1]['imagined_return']:.2f}; wrote {out} (policy "
        f"{record['policy_id']}), {out.with_suffix('.json')} and {out.with_suffix('.png')}"
    )
    return 0
