"""`dlgpd evaluate` command: load model and evidence, run trials, print and save the record."""

from __future__ import annotations

import dataclasses
import os
import sys
import time

import torch
from gp_dynamics.data import load_rollouts, select_rollouts, unfinished_note
from gp_dynamics.evidence import build_evidence
from gp_dynamics.fitness import unfit_warning
from gp_dynamics.model import Dynamics, load_model, mean_snapshots
from gp_dynamics.neural import NeuralConfig, NeuralMean, finetune, load_ensemble, transition_data
from gp_dynamics.posterior import FusedMean
from gp_dynamics.store import GPDynamicsConfig
from gp_dynamics.value import attach_value

from dlgpd_bringup.evaluation import plans_ahead, report, run_trial, summary, trial_series
from planner.cem import CEMConfig
from planner.policies import PlannerConfig, labels_corners
from planner.workers import RolloutWorkers
from sim_bridge.tasks import task_of_record

CEM_PRESETS = {
    "paper": CEMConfig(),
    # the live planner's CEM (planner defaults: one source of truth; its horizon and why:
    # PlannerConfig.horizon)
    "fast": PlannerConfig(policy="cem").cem(),
}


def cem_config(args) -> CEMConfig:
    config = CEM_PRESETS[args.cem]
    overrides = {
        k: getattr(args, k)
        for k in ("candidates", "iterations", "horizon", "noise_beta", "corners")
        if getattr(args, k, None) is not None
    }
    if "candidates" in overrides:
        overrides["elites"] = max(1, overrides["candidates"] // 10)
        overrides["keep_elites"] = min(config.keep_elites, overrides["elites"])
    return dataclasses.replace(config, **overrides)


def _neural_dynamics(args, loaded, evidence) -> tuple[NeuralMean, dict]:
    """The neural baseline of ``args.neural`` fine-tuned on the evidence's transitions."""
    net, record = load_ensemble(args.neural, loaded.checkpoint_id)
    config = NeuralConfig(**record["config"])
    if args.finetune_steps is not None:
        config = dataclasses.replace(config, finetune_steps=args.finetune_steps)
    x, y = transition_data(
        evidence.states, evidence.actions, evidence.next_states, evidence.rewards
    )
    tuned, seconds = finetune(net, x, y, config)
    return NeuralMean(tuned), {
        "path": str(args.neural),
        "base_transitions": record["transitions"],
        "finetune_steps": config.finetune_steps,
        "finetune_transitions": int(x.shape[0]),
        "finetune_s": seconds,
    }


def run_evaluation(args) -> int:
    if args.inducing_points is None:
        args.inducing_points = GPDynamicsConfig.inducing_points  # the live graph's default
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    if args.refit_steps < 0:
        raise SystemExit(f"evaluate: --refit-steps must be >= 0, got {args.refit_steps}")
    if args.refit_points is None:
        args.refit_points = GPDynamicsConfig.refit_points  # the live graph's default
    if args.refit_points < 0:
        raise SystemExit(f"evaluate: --refit-points must be >= 0, got {args.refit_points}")
    if args.refit_steps and args.neural:
        raise SystemExit("evaluate: --refit-steps re-fits the GPs; --neural plans without them")
    loaded = load_model(args.model)
    warning = unfit_warning(loaded.record, args.model)
    if warning:
        print(f"evaluate: {warning}", file=sys.stderr, flush=True)
    model = loaded.model
    task = task_of_record(loaded.record)
    task.variant(args.variant)
    pool = load_rollouts(args.evidence, model.network.resolution, task=task.name)
    note = unfinished_note(pool)
    if note:
        print(f"evaluate: WARNING: evidence: {note}", file=sys.stderr, flush=True)
    chosen = select_rollouts(pool, args.max_rollouts, args.evidence_seed)
    adapt_started = time.monotonic()
    evidence = build_evidence(model, chosen, checkpoint_id=loaded.checkpoint_id)
    refit_info = None
    if args.refit_steps:  # the GPs' hyperparameters re-fitted on this evidence
        from gp_dynamics.refit import refit

        model, refit_info = refit(
            model,
            evidence,
            args.refit_steps,
            points=args.refit_points,
            reward=not args.success_model,  # planning on labels: the reward GP is not used
        )
    neural_record = None
    if args.neural and (args.success_model or args.reward_samples):
        raise SystemExit("--neural plans on its own reward head (no --success-model or samples)")
    if args.neural:  # adapting: encoding the evidence (above), then fine-tuning on it
        dynamics, neural_record = _neural_dynamics(args, loaded, evidence)
    elif args.reward_samples:
        if args.posterior != "exact":
            raise SystemExit("--reward-samples needs --posterior exact (predictive variances)")
        dynamics = Dynamics(model, evidence)
    elif args.success_model:
        from gp_dynamics.labelled import LabelledMean
        from gp_dynamics.success import load_success_record

        success, _ = load_success_record(args.success_model, loaded.checkpoint_id)
        dynamics = LabelledMean(
            *mean_snapshots(model, evidence, args.posterior, args.inducing_points), success
        )
        print(f"evaluate: planning on {args.success_model} (reward: labels)", flush=True)
    else:
        dynamics = FusedMean(
            *mean_snapshots(model, evidence, args.posterior, args.inducing_points)
        )
    # the terminal value: on the GP mean snapshot (as the live graph's), and on the neural
    # baseline's own predictions, so both plan the same objective
    valued = isinstance(dynamics, (FusedMean, NeuralMean))
    if args.value_gamma is None:  # the live graph's default, where a snapshot can carry one
        args.value_gamma = GPDynamicsConfig.value_gamma if valued else 0.0
    value_info = None
    if args.value_gamma:
        if not valued:
            raise SystemExit("--value-gamma needs the GP mean snapshot (no --reward-samples)")
        value_info = attach_value(dynamics, evidence, args.value_gamma).value.info
    # what adapting to this evidence cost: encoding it and conditioning the GPs (the offline
    # counterpart of a swap), or fine-tuning the neural baseline on it
    adaptation_s = time.monotonic() - adapt_started
    # corners: the user's choice, else on when planning on labels (one override, in cem_config)
    args.corners = labels_corners(getattr(args, "corners", None), bool(args.success_model))
    config = cem_config(args)
    config = dataclasses.replace(
        config, action_low=-task.action_bound, action_high=task.action_bound
    )
    if (
        args.cem == "fast"
        and getattr(args, "horizon", None) is None
        and task.plan_horizon is not None
    ):
        config = dataclasses.replace(config, horizon=task.plan_horizon)
    if args.method is None:  # iLQR needs the mean snapshot, not sampled rewards
        args.method = "cem" if args.reward_samples or args.neural else PlannerConfig.method
    policy = None
    if args.method == "policy":
        from planner.actor import PolicyError, load_policy

        if not args.policy:
            raise SystemExit("evaluate: --method policy needs --policy FILE (dlgpd train-policy)")
        try:
            policy = load_policy(args.policy, loaded.checkpoint_id)
        except PolicyError as exc:
            raise SystemExit(f"evaluate: {exc}") from None
    elif args.policy:
        raise SystemExit("evaluate: --policy is used by --method policy only")
    if args.neural and args.method != "cem":
        raise SystemExit("--neural plans with CEM only (iLQR needs the GP mean's expansions)")
    if args.terminal_weight is None:
        args.terminal_weight = PlannerConfig.terminal_weight
    if args.coast_steps is None:
        args.coast_steps = PlannerConfig.coast_steps
    if args.value_along is None:
        args.value_along = PlannerConfig.value_along
    if args.value_support is None:
        args.value_support = PlannerConfig.value_support
    if args.ahead_radius is None:
        args.ahead_radius = PlannerConfig.ahead_radius
    if args.rollout_workers is None:
        args.rollout_workers = PlannerConfig.rollout_workers
    try:  # the planner's own checks
        args.plan_ahead = plans_ahead(args.plan_ahead, dynamics)
        PlannerConfig(
            value_along=args.value_along,
            value_support=args.value_support,
            ahead_radius=args.ahead_radius,
            rollout_workers=args.rollout_workers,
        )
    except ValueError as exc:
        raise SystemExit(f"evaluate: {exc}") from None
    if args.budget_quantile is None:
        args.budget_quantile = PlannerConfig.budget_quantile
    if args.rollout_workers and not isinstance(dynamics, FusedMean):
        raise SystemExit(
            "evaluate: --rollout-workers score a GP mean snapshot (no --reward-samples)"
        )
    if args.ilqr_iterations is None:
        args.ilqr_iterations = PlannerConfig.ilqr_iterations
    if args.plan_budget is None:
        args.plan_budget = PlannerConfig.plan_budget if args.cem == "fast" else 0.0
    print(
        f"evaluate: model {args.model} ({loaded.checkpoint_id}), evidence {evidence.rollouts} "
        f"rollouts / {evidence.transitions} transitions of {list(evidence.variants)} "
        f"(id {evidence.evidence_id}), variant {args.variant}, method {args.method}"
        + (f" ({args.policy}, policy {policy.policy_id})" if policy else "")
        + ", CEM "
        f"{config.candidates} x "
        f"{config.iterations} h{config.horizon} noise beta {config.noise_beta:g}"
        + (f" (budget {args.plan_budget * 1e3:.0f} ms)" if args.plan_budget else "")
        + f", {args.posterior} posterior"
        + (f" ({args.inducing_points} inducing points)" if args.posterior == "sparse" else "")
        + (f"; neural baseline {args.neural}" if args.neural else "")
        + (f", terminal value gamma {args.value_gamma}" if args.value_gamma else "")
        + (f", value along the plan x {args.value_along}" if args.value_along else "")
        + (
            f" (dropped below support {args.value_support:g})"
            if args.value_gamma and args.value_support
            else ""
        )
        + f"; adapted to the evidence in {adaptation_s:.2f} s"
        + (
            f" (with {refit_info.steps} hyperparameter refit steps on "
            f"{refit_info.points[0]} transitions, {refit_info.seconds:.1f} s: "
            f"transition NLL {refit_info.transition_nll[0]:.2f} -> "
            f"{refit_info.transition_nll[1]:.2f}, reward {refit_info.reward_nll[0]:.2f} -> "
            f"{refit_info.reward_nll[1]:.2f})"
            if refit_info
            else ""
        ),
        flush=True,
    )
    workers = RolloutWorkers(args.rollout_workers) if args.rollout_workers else None
    try:
        trials = trial_series(
            args.episodes,
            args.seed,
            lambda seed: run_trial(
                loaded,
                dynamics,
                config,
                args.variant,
                seed,
                args.steps,
                args.reward_samples,
                args.method,
                args.ilqr_iterations,
                args.plan_budget or None,
                task=task.name,
                terminal_weight=args.terminal_weight,
                coast_steps=args.coast_steps,
                budget_quantile=args.budget_quantile,
                policy=policy,
                value_along=args.value_along,
                value_support=args.value_support,
                plan_ahead=args.plan_ahead,
                ahead_radius=args.ahead_radius,
                workers=workers,
            ),
        )
    finally:
        if workers is not None:
            workers.close()
    record = summary(trials) | {
        "model": str(args.model),
        "checkpoint_id": loaded.checkpoint_id,
        "evidence": {
            "bags": list(args.evidence),
            "rollouts": evidence.rollouts,
            "evidence_seed": args.evidence_seed,
            "evidence_id": evidence.evidence_id,
            "variants": list(evidence.variants),
            "files_without_footer": pool.unfinished,
        },
        "task": task.name,
        "variant": args.variant,
        "cem": dataclasses.asdict(config),
        "method": args.method,
        "policy": None
        if policy is None
        else {"path": str(args.policy), "policy_id": policy.policy_id, "record": policy.record},
        "ilqr_iterations": args.ilqr_iterations,
        "terminal_weight": args.terminal_weight,
        "coast_steps": args.coast_steps,
        "value_along": args.value_along,
        "value_support": args.value_support,
        "plan_ahead": args.plan_ahead,
        "ahead_radius": args.ahead_radius,
        "budget_quantile": args.budget_quantile,
        "rollout_workers": args.rollout_workers,
        "rollout_workers_lost": workers.counters["workers_lost"] if workers else 0,
        "value_gamma": args.value_gamma,
        "value": value_info,
        "plan_budget": args.plan_budget or None,
        "reward_samples": args.reward_samples,
        "posterior": args.posterior,
        "inducing_points": args.inducing_points if args.posterior == "sparse" else None,
        "dynamics": "neural" if args.neural else "gp",
        "neural": neural_record,
        "adaptation_s": adaptation_s,
        "refit": dataclasses.asdict(refit_info) if refit_info else None,
    }
    report(record, args.json)
    return 0
