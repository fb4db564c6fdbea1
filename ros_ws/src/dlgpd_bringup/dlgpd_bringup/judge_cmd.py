"""`dlgpd judge`: the fitness verdict of a trained model on any recording (no simulator).

The GPs are conditioned on the first ``--evidence-rollouts`` rollouts of the bags and predict
the next ``--episodes`` open loop (``training.validate``, the numbers ``fitness.judge``
rules on). Use it on a recording the model never saw (the most honest check a real robot
allows), or to re-judge a model whose record predates the verdict set. ``--write`` appends
the judgement to the model's ``model.json`` (``judgements``; the newest one is the model's
verdict from then on, for ``control`` and ``evaluate`` too); the weights are untouched.

``--verdict-set`` re-judges the model on the verdict set of its own training instead (rebuilt
from the record: the training bags, checked by digest, the seed and the validation settings),
so a model trained before a rule changed is judged on the very episodes ``train`` judged.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import torch
from gp_dynamics.data import WINDOW, bag_digest, load_rollouts
from gp_dynamics.fitness import judge_record
from gp_dynamics.model import load_model
from gp_dynamics.training import TrainConfig, judged_numbers, training_verdict_set, validate
from latent_encoder.checkpoint import RECORD

from sim_bridge.tasks import task_of_record


def _own_verdict_set(record: dict, resolution: int, task: str):
    """The training set and verdict set of the model's own training, from its record."""
    sources = record.get("source_bags") or []
    if not sources or "train_config" not in record:
        raise ValueError(
            "the model's record names no training bags or settings: --verdict-set "
            "needs a model trained by `dlgpd train`; judge it on --bags instead"
        )
    for source in sources:
        if not Path(source["path"]).exists():
            raise ValueError(f"{source['path']} (a training bag of the model) is missing")
        if bag_digest(source["path"]) != source["sha256"]:
            raise ValueError(
                f"{source['path']} is not the bag the model trained on (its digest differs): "
                "the verdict set cannot be rebuilt; judge it on --bags instead"
            )
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    config = TrainConfig(**{k: v for k, v in record["train_config"].items() if k in names})
    config = dataclasses.replace(config, seed=record.get("seed", config.seed))
    rollouts = load_rollouts(
        [s["path"] for s in sources],
        resolution,
        record["episodes"],
        task=task,
        window=record.get("window") or WINDOW,
    )
    if rollouts.episodes != record["episodes"]:
        raise ValueError(
            f"the training bags give {rollouts.episodes} rollouts, the record says "
            f"{record['episodes']}: the verdict set cannot be rebuilt"
        )
    train_set, judged = training_verdict_set(rollouts, config)
    return train_set, judged, config, sources


def run_judge(args: argparse.Namespace) -> int:
    if args.episodes < 1 or args.evidence_rollouts < 1:
        raise ValueError("--episodes and --evidence-rollouts must be >= 1")
    if bool(args.bags) == bool(args.verdict_set):
        raise ValueError(
            "give --bags (judge on a recording) or --verdict-set (on the model's "
            "own training verdict set), not both or neither"
        )
    loaded = load_model(args.model)
    model = loaded.model
    torch.set_num_threads(args.threads)
    task = task_of_record(loaded.record).name
    if args.verdict_set:
        evidence, judged, config, sources = _own_verdict_set(
            loaded.record, model.network.resolution, task
        )  # sources: the bags with the digests just checked
        where = "its own training's verdict set"
    else:
        sources = None
        needed = args.evidence_rollouts + args.episodes
        rollouts = load_rollouts(args.bags, model.network.resolution, needed, task=task)
        if rollouts.episodes < args.evidence_rollouts + 1:
            raise ValueError(
                f"the bags hold {rollouts.episodes} rollouts; judging needs "
                f"{args.evidence_rollouts} for the GP evidence and at least one more to predict"
            )
        evidence = rollouts.subset(list(range(args.evidence_rollouts)))
        judged = rollouts.subset(list(range(args.evidence_rollouts, rollouts.episodes)))
        config = TrainConfig(validation_evidence=args.evidence_rollouts)
        where = ", ".join(map(str, args.bags))
    started = time.monotonic()
    with torch.no_grad():
        v = validate(model, evidence, judged, config, decisions=True)
    verdict = judge_record(v)
    decision = (
        f"; decision error h{v['horizon']} {v['decision_error']:.3f}"
        if "decision_error" in v
        else ""
    )
    if "reward_aliasing" in v:
        decision += (
            f"; reward aliasing {v['reward_aliasing']:.5f} of {v['alias_pairs']} latent-neighbour "
            f"pairs (largest gap {v['alias_gap_max']:.2f} reward spreads)"
        )
    print(
        f"judge: {args.model} ({loaded.checkpoint_id}) on {v['episodes']} episodes of "
        f"{where}, GP evidence {v['evidence_rollouts']} rollouts: "
        f"latent RMSE h1 {v['latent_rmse'][0]:.3f} h{v['horizon']} {v['latent_rmse'][-1]:.3f}; "
        f"image MAE h{v['horizon']} {v['image_mae'][-1]:.4f}; open-loop reward RMSE "
        f"h{v['horizon']} {v['reward_rmse_open_loop'][-1]:.3f}{decision} "
        f"({time.monotonic() - started:.1f} s)"
    )
    if not args.verdict_set and v["episodes"] < args.episodes:
        print(
            f"judge: note: only {v['episodes']} of the {args.episodes} episodes asked for were "
            "in the bags; fewer episodes make a noisier verdict"
        )
    print(f"judge: model judged {verdict.summary()}")
    print(f"  (rule: {verdict.rule})")
    if args.write:
        record = dict(loaded.record)
        entry = {
            "bags": sources or [{"path": str(b), "sha256": bag_digest(b)} for b in args.bags],
            "verdict_set": bool(args.verdict_set),
            **judged_numbers(v),
            "fitness": verdict.as_dict(),
            "judged_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        record["judgements"] = [*record.get("judgements", []), entry]
        path = Path(args.model) / RECORD
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(record, indent=2))
        os.replace(tmp, path)
        print(f"judge: judgement appended to {path} (the model's verdict from now on)")
    return 0 if verdict.fit else 1
