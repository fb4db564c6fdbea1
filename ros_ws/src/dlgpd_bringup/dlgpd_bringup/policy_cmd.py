"""`dlgpd train-policy`: a latent actor-critic learned in imagination on a model's GPs.

Conditions the model's GPs on evidence rollouts exactly as ``dlgpd evaluate`` does (the same
draw, posterior and inducing points), then trains ``planner.actor`` on imagined rollouts from
the evidence's encoded states and writes the policy with its provenance and learning curve;
``dlgpd evaluate --method policy --policy PATH`` and the planner's ``policy_file`` run it.

With ``--seeds C --select-trials N`` it learns C policies (seeds ``seed`` .. ``seed + C - 1``)
and keeps the one whose deterministic actor did best in N real trials of the model's task
(ROS-free env, starts ``select_seed`` .. ``select_seed + N - 1``, none of the evaluation's).
The imagined return cannot choose: it ranks the seeds the wrong way round (README, "A learned
policy"). The trials are real-environment steps; the policy's record counts them.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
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
    PolicyRuntime,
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


SELECT_SEED = 5000  # the first selection start: far from the evaluations' seeds (0, 20, 100..)


def selection_variant(args: argparse.Namespace, variants) -> str:
    """The variant the selection trials run in: ``--variant``, else the one variant of the
    evidence (the world the policy was learned for); a clear exit when it is ambiguous."""
    if args.variant:
        return args.variant
    names = sorted(set(variants))
    if len(names) != 1:
        raise SystemExit(
            f"train-policy: the evidence holds variants {names}; say which world the selection "
            "trials run in (--variant)"
        )
    return names[0]


def check_selection(args: argparse.Namespace) -> None:
    """Refuse several seeds without selection trials, and counts below their minimum."""
    if args.seeds < 1 or args.select_trials < 0:
        raise SystemExit("train-policy: need --seeds >= 1 and --select-trials >= 0")
    if args.seeds > 1 and not args.select_trials:
        raise SystemExit(
            "train-policy: --seeds needs --select-trials N: the imagined return ranks "
            "policies the wrong way round, so only real trials can choose among them"
        )


def learn_and_select(
    args: argparse.Namespace,
    config: ActorConfig,
    learn: Callable[[ActorConfig], TrainedPolicy],
    judge: Callable[[TrainedPolicy, str, int], object],
    variant: str | None,
) -> tuple[TrainedPolicy, ActorConfig, dict | None]:
    """Learn ``args.seeds`` policies (``config.seed`` + 0, 1, ..), and with
    ``args.select_trials`` N judge each by ``judge(trained, label, start_seed)`` (a trial with
    ``total`` and ``success``) from starts ``args.select_seed`` + 0 .. N - 1. Returns the kept
    policy (best mean selection return; a tie keeps the earlier seed), its config and the
    selection's record (None without selection trials)."""
    start = SELECT_SEED if args.select_seed is None else args.select_seed
    starts = [start + j for j in range(args.select_trials)]
    best, rows = None, []
    for c in range(args.seeds):
        cfg = dataclasses.replace(config, seed=config.seed + c)
        if args.seeds > 1:
            print(f"train-policy: candidate {c + 1}/{args.seeds} (seed {cfg.seed})", flush=True)
        trained = learn(cfg)
        if not starts:
            return trained, cfg, None
        trials = [judge(trained, f"candidate-{cfg.seed}", s) for s in starts]
        row = {
            "seed": cfg.seed,
            "imagined_return": trained.history[-1]["imagined_return"],
            "selection_returns": [round(t.total, 3) for t in trials],
            "selection_return": float(np.mean([t.total for t in trials])),
            "selection_solved": sum(bool(t.success) for t in trials),
            "real_steps": sum(len(t.rewards) for t in trials),
        }
        rows.append(row)
        print(
            f"train-policy: seed {cfg.seed}: selection return {row['selection_return']:.1f} "
            f"({row['selection_solved']}/{len(starts)} solved), imagined "
            f"{row['imagined_return']:.1f}",
            flush=True,
        )
        if best is None or row["selection_return"] > best[0]:
            best = (row["selection_return"], trained, cfg)
    kept = best[2].seed
    record = {
        "trials": len(starts),
        "select_seed": start,
        "variant": variant,
        "candidates": rows,
        "kept_seed": kept,
        "real_steps": sum(r["real_steps"] for r in rows),
    }
    print(
        f"train-policy: kept seed {kept} (selection return {best[0]:.1f}); the selection "
        f"used {record['real_steps']} real steps",
        flush=True,
    )
    return best[1], best[2], record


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
    check_selection(args)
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
    variant = selection_variant(args, evidence.variants) if args.select_trials else None
    print(
        f"train-policy: model {args.model} ({loaded.checkpoint_id}), evidence "
        f"{evidence.rollouts} rollouts / {evidence.transitions} transitions (id "
        f"{evidence.evidence_id}), {args.posterior} posterior, reward "
        f"{'labels: ' + str(args.success_model) if args.success_model else 'dense (reward GP)'}"
        f"; {config}",
        flush=True,
    )
    started = time.monotonic()

    def learn(cfg: ActorConfig) -> TrainedPolicy:
        return train_policy(
            step, evidence.states, [-bound] * k, [bound] * k, cfg, progress=progress, init=init
        )

    from dlgpd_bringup.evaluate_cmd import CEM_PRESETS
    from dlgpd_bringup.evaluation import run_trial

    # the selection trials' planner settings (unused by method policy, but run_trial takes them)
    cem = dataclasses.replace(CEM_PRESETS["fast"], action_low=-bound, action_high=bound)
    fused = FusedMean(*snapshots)

    def judge(trained: TrainedPolicy, label: str, seed: int):
        return run_trial(
            loaded,
            fused,
            cem,
            variant,
            seed,
            method="policy",
            task=task.name,
            policy=PolicyRuntime.of(trained, label),
        )

    trained, config, selection = learn_and_select(args, config, learn, judge, variant)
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
            "selection": selection,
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
