"""`dlgpd improve --live`: SOLAR's loop through the live graph.

Each iteration is one `dlgpd control` run with its own bag (``OUT/iterK/bag``): the graph plans
on the iteration's success model (gp_dynamics ``reward: labels``; the sim publishes no reward),
a labeller labels the trials - the scripted labeller node standing in for a person, or a person
at the keyboard in another terminal (`dlgpd label`) - and the recorder records the labels with
the camera frames. Then the success model is refitted on the starting labels plus every
iteration's recorded labels (the frozen encoder's latents of the recorded frames, as
`train-reward` reads them), and the next iteration plans on it. The GP evidence stays fixed
(growing it with the loop's episodes made the offline loop worse, README). The trials' true
returns come from the ground truth (``joint_states``), for evaluation only.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from gp_dynamics.model import load_model
from gp_dynamics.store import GPDynamicsConfig
from gp_dynamics.success import labelled_latents

from dlgpd_bringup.improve import (
    improve_config,
    plot,
    start_labels,
    success_record,
)
from dlgpd_bringup.reward_cmd import SUCCESS_FILE
from recording.dataset import load_episodes

PLANNED_FILE = "success_planned.json"  # the success model an iteration planned on


def control_argv(args, config, iteration: int, folder: Path, planned: Path) -> list[str]:
    """`dlgpd control` arguments of one iteration: its trials, its labeller, its bag."""
    argv = ["control", "--model", args.model, "--evidence", *args.evidence]
    argv += ["--max-rollouts", str(args.max_rollouts), "--evidence-seed", str(args.evidence_seed)]
    argv += ["--episodes", str(config.episodes), "--steps", str(args.steps)]
    argv += ["--seed", str(config.seed + iteration * config.episodes)]  # fresh starts
    argv += ["--success-model", str(planned), "--bag", str(folder / "bag")]
    argv += ["--json", str(folder / "control.json"), "--labeller", args.labeller]
    argv += ["--label-mode", config.mode, "--label-delay", str(config.delay)]
    argv += ["--label-flip-rate", str(config.flip_rate), "--bag-root", args.bag_root]
    if args.realtime:
        argv.append("--realtime")
    if args.method:
        argv += ["--method", args.method]
    if args.value_gamma is not None:
        argv += ["--value-gamma", str(args.value_gamma)]
    if args.namespace:
        argv += ["--namespace", args.namespace]
    if args.domain_id is not None:
        argv += ["--domain-id", str(args.domain_id)]
    return argv


def run_improve_live(args) -> int:
    from dlgpd_bringup.cli import build_parser
    from dlgpd_bringup.control import control

    refused = [
        flag
        for flag, given in (
            ("--grow-evidence", args.grow_evidence),
            ("--plan-budget", args.plan_budget),
            ("--cem", args.cem != "fast"),
            ("--candidates", args.candidates is not None),
            ("--iterations-cem", args.iterations_cem is not None),
            ("--horizon", args.horizon is not None),
            ("--posterior", args.posterior != "sparse"),
            ("--ilqr-iterations", args.ilqr_iterations is not None),
            ("--inducing-points", args.inducing_points != GPDynamicsConfig.inducing_points),
        )
        if given
    ]
    if refused:
        raise ValueError(
            f"{', '.join(refused)}: offline settings; the live loop plans with the graph's planner "
            "and gp_dynamics as `dlgpd control` does (its evidence stays fixed)"
        )
    config = improve_config(args)
    torch.set_num_threads(2)
    loaded = load_model(args.model)
    labels = start_labels(loaded, args.labels, args.unlabelled)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    parser = build_parser()
    print(
        f"improve --live: model {args.model} ({loaded.checkpoint_id}); "
        f"{labels.counts['solved']} solved / {labels.counts['failed']} failed labels from "
        f"{args.labels}; labeller {args.labeller} ({config.mode} mode); {config}",
        flush=True,
    )
    success = labels.fit(config)
    history = []
    bags = []
    for iteration in range(config.iterations):
        started = time.monotonic()
        folder = out / f"iter{iteration + 1}"
        if folder.exists() and any(folder.iterdir()):
            raise FileExistsError(f"{folder} exists; choose another --out")
        folder.mkdir(parents=True)
        planned = folder / PLANNED_FILE
        used = labels.counts
        record = success_record(
            loaded, args.labels + bags, labels, config, success, args.unlabelled, folder / "bag"
        )
        planned.write_text(json.dumps(record, indent=1))
        code = control(parser.parse_args(control_argv(args, config, iteration, folder, planned)))
        if code:
            raise RuntimeError(f"iteration {iteration + 1}: dlgpd control failed (exit {code})")
        if not (folder / "control.json").is_file():  # control stops quietly on Ctrl-C
            print(
                f"improve --live: stopped during iteration {iteration + 1} (its trials did not "
                f"finish; what was recorded is in {folder / 'bag'})",
                file=sys.stderr,
            )
            return 130
        trials = json.loads((folder / "control.json").read_text())["episodes"]
        episodes = load_episodes(folder / "bag").episodes
        # frame mode: frames nobody pressed for count as failed (as the offline loop's)
        s, a, y = labelled_latents(loaded.model, episodes, config.mode == "frame")
        if len(y):
            labels.add(s, a, y)
        bags.append(str(folder / "bag"))
        success = labels.fit(config)
        returns = [float(t["return"]) for t in trials]
        entry = {
            "iteration": iteration + 1,
            "labels_used": used,
            "successes": int(sum(bool(t["success"]) for t in trials)),
            "episodes": len(trials),
            "mean_true_return": float(np.mean(returns)),
            "returns": returns,
            "seeds": [config.seed + iteration * config.episodes + k for k in range(len(trials))],
            "new_labels": {"solved": int(y.sum()), "failed": int(len(y) - y.sum())},
            "labelled_episodes": int(sum(bool((e.labels >= 0).any()) for e in episodes)),
            "bag": str(folder / "bag"),
            "seconds": time.monotonic() - started,
        }
        history.append(entry)
        print(
            f"improve --live: iteration {iteration + 1}: {entry['successes']}/{len(trials)} "
            f"swing-ups, mean true return {entry['mean_true_return']:.1f} (planned on "
            f"{used['solved']} solved / {used['failed']} failed labels; new "
            f"{entry['new_labels']['solved']} solved / {entry['new_labels']['failed']} failed; "
            f"{entry['seconds']:.0f} s)",
            flush=True,
        )
    record = success_record(
        loaded, args.labels + bags, labels, config, success, args.unlabelled, bags[-1]
    )
    record["improve"] |= {"iterations_run": len(history), "live": True, "labeller": args.labeller}
    (out / SUCCESS_FILE).write_text(json.dumps(record, indent=1))
    (out / "improve.json").write_text(
        json.dumps(
            {"config": record["improve"], "labeller": args.labeller, "iterations": history},
            indent=1,
        )
    )
    plot(history, out / "improve.png", f"live graph, {args.labeller} labeller")
    print(
        f"improve --live: wrote {out / SUCCESS_FILE}, {out / 'improve.json'}, "
        f"{out / 'improve.png'}; the iterations' bags in {out}/iter*/bag"
    )
    return 0
