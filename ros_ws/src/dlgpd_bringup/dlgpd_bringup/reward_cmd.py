"""`dlgpd train-reward`: SOLAR's success model from labelled bags, added to a model folder."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
from gp_dynamics.data import bag_digest
from gp_dynamics.model import load_model
from gp_dynamics.success import CURVATURE, fit_success, free_dims, labelled_latents

from recording.dataset import load_episodes

SUCCESS_FILE = "success.json"


def _auc(score: np.ndarray, truth: np.ndarray) -> float:
    truth = truth.astype(bool)
    positives, negatives = int(truth.sum()), int((~truth).sum())
    if not positives or not negatives:
        return float("nan")
    ranks = np.argsort(np.argsort(score)) + 1
    return float((ranks[truth].sum() - positives * (positives + 1) / 2) / (positives * negatives))


def run_train_reward(args) -> int:
    if args.curvature is None:
        args.curvature = CURVATURE
    loaded = load_model(args.model)
    episodes = []
    for bag in args.bags:
        episodes += load_episodes(bag).episodes
    s, a, y = labelled_latents(loaded.model, episodes, args.unlabelled == "failed")
    free = free_dims(loaded.model)
    # held-out check: a seeded fifth of the labelled frames
    rng = np.random.default_rng(args.seed)
    test = rng.random(len(y)) < 0.2
    held_out = {}
    if len(set(y[~test])) == 2 and len(set(y[test])) == 2:
        trial = fit_success(
            s[~test], a[~test], y[~test], l2=args.l2, curvature=args.curvature, free=free
        )
        p = trial.probability(s[test], a[test])
        predicted = p > 0.5
        truth = y[test] == 1
        held_out = {
            "frames": int(test.sum()),
            "auc": _auc(trial.logits(s[test], a[test]), truth),
            "balanced_accuracy": float(
                0.5 * (predicted[truth].mean() + (~predicted[~truth]).mean())
            ),
        }
    model = fit_success(s, a, y, l2=args.l2, curvature=args.curvature, free=free)
    record = {
        "format": "dlgpd-success/1",
        "model_checkpoint_id": loaded.checkpoint_id,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "command": " ".join(
            ["./dlgpd", "train-reward", "--model", str(args.model), "--bags", *map(str, args.bags)]
            + (["--l2", str(args.l2)] if args.l2 != 1e-2 else [])
            + (["--curvature", str(args.curvature)] if args.curvature != CURVATURE else [])
            + (["--unlabelled", args.unlabelled] if args.unlabelled != "ignore" else [])
            + (["--out", str(args.out)] if args.out else [])
        ),
        "source_bags": [{"path": str(b), "sha256": bag_digest(b)} for b in args.bags],
        "episodes": len(episodes),
        "labels": {"solved": int(y.sum()), "failed": int(len(y) - y.sum())},
        "l2": args.l2,
        "curvature": args.curvature,
        "free_dims": list(free),  # gp_dynamics.success.free_dims of the model
        "unlabelled": args.unlabelled,
        "held_out": held_out,
        "reward": "log p(f = 1 | s, a) (gp_dynamics.success)",
        "success_model": model.to_dict(),
    }
    out = Path(args.out) if args.out else Path(args.model) / SUCCESS_FILE
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(record, indent=1))
    os.replace(tmp, out)  # a reader never sees half a file
    check = (
        f"held-out AUC {held_out['auc']:.3f}, balanced accuracy "
        f"{held_out['balanced_accuracy']:.3f} on {held_out['frames']} frames"
        if held_out
        else "too few labels of each kind for a held-out check"
    )
    print(
        f"train-reward: {record['labels']['solved']} solved and {record['labels']['failed']} "
        f"failed labelled frames from {len(episodes)} episodes; {check}; wrote {out}"
    )
    return 0
