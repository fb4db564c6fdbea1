"""`dlgpd train-policy` and `dlgpd evaluate` on a D2E model folder (``family: d2e``).

A D2E model's recurrent GP is sparse and carries its own inducing points, so nothing is
conditioned on evidence: the bags given as ``--evidence`` are the replay states the actor
imagines from (train-policy), and are not used by evaluate. Control runs on the lag-stacked
RGP state (``gp_dynamics.d2e_control``): method ``policy`` (the actor), or ``cem``, ``ilqr`` or
``cem_ilqr`` on the RGP's closed-form means (``planner.methods.RGPPlanner``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import torch
from gp_dynamics.data import bag_digest, load_rollouts, select_rollouts


def model_family(folder) -> str:
    """The ``family`` a model folder's record names ("dlgpd" when it names none or cannot be
    read: the DLGPD loader then says what is wrong with it)."""
    try:
        return json.loads((Path(folder) / "model.json").read_text()).get("family", "dlgpd")
    except (OSError, ValueError, AttributeError):
        return "dlgpd"


def _load(args):
    from gp_dynamics import d2e
    from gp_dynamics.rgp import RGPMean

    from sim_bridge.tasks import task_of_record

    model, record = d2e.load_model(args.model)
    return model, record, RGPMean(model.dynamics), task_of_record(record)


def _refuse(args, flags: dict[str, object], command: str) -> None:
    """Exit with a clear message when a DLGPD-only option was given for a d2e model."""
    given = [flag for flag, default in flags.items() if getattr(args, flag, default) != default]
    if given:
        names = ", ".join("--" + f.replace("_", "-") for f in given)
        raise SystemExit(
            f"{command}: {names} apply to DLGPD models; {args.model} is a d2e model (its sparse "
            "GPs carry their own inducing points and reward)"
        )


def run_train_policy_d2e(args: argparse.Namespace) -> int:
    from gp_dynamics.d2e_control import encoded_states

    from dlgpd_bringup.evaluation import run_d2e_trial
    from dlgpd_bringup.policy_cmd import (
        _plot,
        actor_config,
        check_selection,
        initial_policy,
        learn_and_select,
        progress,
        selection_variant,
    )
    from planner.actor import PolicyRuntime, save_policy, train_policy
    from planner.cem import CEMConfig

    _refuse(args, {"success_model": None, "inducing_points": None}, "train-policy")
    check_selection(args)
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    model, record, mean, task = _load(args)
    init = initial_policy(args, record["checkpoint_id"])  # checked before the replay is encoded
    pool = load_rollouts(args.evidence, model.network.resolution, task=task.name)
    chosen = select_rollouts(pool, args.max_rollouts, args.evidence_seed)
    starts = encoded_states(model, chosen)
    config = actor_config(args)
    bound, k = task.action_bound, model.action_dim
    out = Path(args.out or Path(args.model) / "policy").with_suffix(".safetensors")
    variant = selection_variant(args, chosen.variants) if args.select_trials else None
    print(
        f"train-policy: d2e model {args.model} ({record['checkpoint_id']}), imagining from "
        f"{starts.shape[0]} lag-stacked states (size {starts.shape[1]}) of {chosen.episodes} "
        f"replay rollouts, on the RGP's means; {config}",
        flush=True,
    )
    started = time.monotonic()

    def learn(cfg):
        return train_policy(
            mean.imagine, starts, [-bound] * k, [bound] * k, cfg, progress=progress, init=init
        )

    cem = CEMConfig(action_low=-bound, action_high=bound)  # unused by method policy

    def judge(trained, label: str, seed: int):
        return run_d2e_trial(
            model,
            mean,
            "policy",
            cem,
            variant,
            seed,
            task=task.name,
            policy=PolicyRuntime.of(trained, label),
        )

    trained, config, selection = learn_and_select(args, config, learn, judge, variant)
    saved = save_policy(
        out,
        trained,
        {
            "checkpoint_id": record["checkpoint_id"],
            "model": str(args.model),
            "family": "d2e",
            "task": task.name,
            "state": "lag-stacked (z_t .. z_t-L+1, a_t-1 .. a_t-L+1)",
            "lag": model.config.rgp.lag,
            "config": dataclasses.asdict(config),
            "evidence": {
                "bags": [{"path": str(b), "sha256": bag_digest(b)} for b in args.evidence],
                "rollouts": chosen.episodes,
                "evidence_seed": args.evidence_seed,
                "use": "replay start states",
            },
            "reward": "dense",
            "selection": selection,
        },
    )
    _plot(out.with_suffix(".png"), trained.history, config.eval_steps)
    print(
        f"train-policy: {config.updates} updates in {time.monotonic() - started:.1f} s, "
        f"imagined return {trained.history[0]['imagined_return']:.2f} -> "
        f"{trained.history[-1]['imagined_return']:.2f}; wrote {out} (policy "
        f"{saved['policy_id']})"
    )
    return 0


def run_evaluation_d2e(args: argparse.Namespace) -> int:
    from dlgpd_bringup.control import ahead_default
    from dlgpd_bringup.evaluate_cmd import cem_config
    from dlgpd_bringup.evaluation import D2E_METHODS, report, run_d2e_trial, summary, trial_series
    from planner.actor import PolicyError, load_policy
    from planner.policies import PlannerConfig

    _refuse(
        args,
        {
            "reward_samples": 0,
            "success_model": None,
            "neural": None,
            "value_gamma": None,
            "terminal_weight": None,
            "coast_steps": None,
            "inducing_points": None,
            "refit_steps": 0,
        },
        "evaluate",
    )
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    model, record, mean, task = _load(args)
    task.variant(args.variant)
    method = args.method or "cem"
    if method not in D2E_METHODS:
        raise SystemExit(
            f"evaluate: a d2e model plans with --method {' or '.join(D2E_METHODS)}, got {method}"
        )
    policy = None
    if method == "policy" and not args.policy:
        raise SystemExit("evaluate: --method policy needs --policy FILE (dlgpd train-policy)")
    if args.policy:  # method policy acts with it; the planners take its critic as terminal value
        try:
            policy = load_policy(args.policy, record["checkpoint_id"])
        except PolicyError as exc:
            raise SystemExit(f"evaluate: {exc}") from None
    config = dataclasses.replace(
        cem_config(args), action_low=-task.action_bound, action_high=task.action_bound
    )
    budget = args.plan_budget or None
    if args.plan_ahead and method == "policy":
        raise SystemExit("evaluate: --plan-ahead plans with cem, ilqr or cem_ilqr, not policy")
    ahead = method != "policy" and bool(ahead_default(args.plan_ahead, d2e=True))
    radius = PlannerConfig.ahead_radius if args.ahead_radius is None else args.ahead_radius
    iterations = args.ilqr_iterations or PlannerConfig.ilqr_iterations
    cem_size = f"CEM {config.candidates} x {config.iterations} h{config.horizon}"
    value = (
        f", terminal value: the critic of {args.policy} (policy {policy.policy_id}, weight "
        f"gamma^H = {policy.gamma**config.horizon:.3f})"
        if policy
        else " (no terminal value: plans see their horizon only; --policy FILE adds one)"
    )
    planning = {
        "cem": f", {cem_size} on the RGP means" + value,
        "ilqr": f", iLQR h{config.horizon} ({iterations} iterations per step) on the RGP means"
        + value,
        "cem_ilqr": f", {cem_size} refined by iLQR ({iterations} iterations) on the RGP means"
        + value,
    }
    print(
        f"evaluate: d2e model {args.model} ({record['checkpoint_id']}), variant {args.variant}, "
        f"method {method}"
        + (f" ({args.policy}, policy {policy.policy_id})" if method == "policy" else "")
        + planning.get(method, "")
        + (", planning each next step ahead" if ahead else "")
        + "; --evidence is not used (the RGP carries its own inducing points)",
        flush=True,
    )
    trials = trial_series(
        args.episodes,
        args.seed,
        lambda seed: run_d2e_trial(
            model,
            mean,
            method,
            config,
            args.variant,
            seed,
            args.steps,
            task=task.name,
            policy=policy,
            plan_budget=budget,
            ilqr_iterations=iterations,
            plan_ahead=ahead,
            ahead_radius=radius,
        ),
    )
    result = summary(trials) | {
        "model": str(args.model),
        "family": "d2e",
        "checkpoint_id": record["checkpoint_id"],
        "task": task.name,
        "variant": args.variant,
        "method": method,
        "cem": dataclasses.asdict(config) if method != "policy" else None,
        "ilqr_iterations": iterations if "ilqr" in method else None,
        "plan_budget": budget,
        "plan_ahead": ahead,
        "policy": None
        if policy is None
        else {"path": str(args.policy), "policy_id": policy.policy_id, "record": policy.record},
        # the planners' terminal value: the policy's critic, weighted gamma^H
        "terminal_value": None
        if policy is None or method == "policy"
        else {"critic_of": policy.policy_id, "weight": policy.gamma**config.horizon},
    }
    report(result, args.json)
    return 0
