"""`dlgpd judge`: the fitness verdict of a trained model on any recording (no simulator).

The GPs are conditioned on the first ``--evidence-rollouts`` rollouts of the bags and predict
the next ``--episodes`` open loop (``training.validate``, the numbers ``fitness.judge``
rules on). Use it on a recording the model never saw (the most honest check a real robot
allows), or to re-judge a model whose record predates the verdict set. ``--write`` appends
the judgement to the model's ``model.json`` (``judgements``; the newest one is the model's
verdict from then on, for ``control`` and ``evaluate`` too); the weights are untouched.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch
from gp_dynamics.data import bag_digest, load_rollouts
from gp_dynamics.fitness import RULE, judge_record
from gp_dynamics.model import load_model
from gp_dynamics.training import TrainConfig, validate
from latent_encoder.checkpoint import RECORD

from sim_bridge.tasks import task_of_record


def run_judge(args: argparse.Namespace) -> int:
    if args.episodes < 1 or args.evidence_rollouts < 1:
        raise ValueError("--episodes and --evidence-rollouts must be >= 1")
    loaded = load_model(args.model)
    model = loaded.model
    torch.set_num_threads(args.threads)
    needed = args.evidence_rollouts + args.episodes
    task = task_of_record(loaded.record).name
    rollouts = load_rollouts(args.bags, model.network.resolution, needed, task=task)
    if rollouts.episodes < args.evidence_rollouts + 1:
        raise ValueError(
            f"the bags hold {rollouts.episodes} rollouts; judging needs "
            f"{args.evidence_rollouts} for the GP evidence and at least one more to predict"
        )
    evidence = rollouts.subset(list(range(args.evidence_rollouts)))
    judged = rollouts.subset(list(range(args.evidence_rollouts, rollouts.episodes)))
    config = TrainConfig(validation_evidence=args.evidence_rollouts)
    started = time.monotonic()
    with torch.no_grad():
        v = validate(model, evidence, judged, config)
    verdict = judge_record(v)
    print(
        f"judge: {args.model} ({loaded.checkpoint_id}) on {v['episodes']} episodes of "
        f"{', '.join(map(str, args.bags))}, GP evidence {v['evidence_rollouts']} rollouts: "
        f"latent RMSE h1 {v['latent_rmse'][0]:.3f} h{v['horizon']} {v['latent_rmse'][-1]:.3f}; "
        f"image MAE h{v['horizon']} {v['image_mae'][-1]:.4f}; open-loop reward RMSE "
        f"h{v['horizon']} {v['reward_rmse_open_loop'][-1]:.3f} "
        f"({time.monotonic() - started:.1f} s)"
    )
    if v["episodes"] < args.episodes:
        print(
            f"judge: note: only {v['episodes']} of the {args.episodes} episodes asked for were "
            "in the bags; fewer episodes make a noisier verdict"
        )
    print(f"judge: model judged {verdict.summary()}")
    print(f"  (rule: {RULE})")
    if args.write:
        record = dict(loaded.record)
        entry = {
            "bags": [{"path": str(b), "sha256": bag_digest(b)} for b in args.bags],
            "episodes": v["episodes"],
            "evidence_rollouts": v["evidence_rollouts"],
            "horizon": v["horizon"],
            "latent_rmse": v["latent_rmse"],
            "image_mae": v["image_mae"],
            "reward_rmse_open_loop": v["reward_rmse_open_loop"],
            "reward_std": v["reward_std"],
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
