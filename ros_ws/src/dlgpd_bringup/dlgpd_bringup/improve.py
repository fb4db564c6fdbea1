"""`dlgpd improve`: SOLAR's label -> refit -> control loop, offline in the ROS-free env.

Each iteration runs M controlled swing-ups that plan on the current success model (``reward:
labels``: the GP transitions of the evidence, log p(solved) as the reward), has the scripted
labeller judge them (``labeler.scripted.replay_episode``: the live node's judge, delay, flips and
label modes), adds the labelled frames to the success model's data and refits it, and (with
``grow_evidence``) appends the episodes' transitions to the GP evidence. The planner never sees a dense reward: the
evidence's reward targets are zeroed (the reward GP is not evaluated under labels), and the
simulator's dense reward is only recorded, as the evaluation's true return.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from gp_dynamics.data import bag_digest, load_rollouts, select_rollouts
from gp_dynamics.evidence import (
    Evidence,
    build_evidence,
    grown,
    live_evidence,
    without_rewards,
)
from gp_dynamics.labelled import LabelledMean
from gp_dynamics.live import LiveEpisode
from gp_dynamics.model import LoadedModel, load_model, mean_snapshots
from gp_dynamics.store import GPDynamicsConfig
from gp_dynamics.success import (
    CURVATURE,
    SuccessModel,
    fit_success,
    free_dims,
    labelled_latents,
)
from gp_dynamics.value import attach_value
from labeler.core import LabelConfig, Labeler
from labeler.scripted import (
    EXPERIMENT,
    EXPERIMENT_MODE,
    ScriptedConfig,
    ScriptedJudge,
    replay_episode,
)

from dlgpd_bringup.evaluation import TRIAL_STEPS, run_trial
from dlgpd_bringup.reward_cmd import SUCCESS_FILE
from planner.cem import CEMConfig
from recording.dataset import load_episodes
from recording.offline import OfflineBag
from sim_bridge.pendulum import DT, JOINT_NAME, TASK_NAME


@dataclass(frozen=True)
class ImproveConfig:
    iterations: int = 5
    episodes: int = 10
    mode: str = EXPERIMENT_MODE  # the labeller's mode (labeler.core.MODES)
    last_n: int = 5
    window: float = 0.5
    delay: float = EXPERIMENT.delay
    flip_rate: float = EXPERIMENT.flip_rate
    seed: int = 0  # start states (seed + episode index) and the labeller's flips
    grow_evidence: bool = False  # growing it with the loop's episodes made control worse
    max_evidence_transitions: int = GPDynamicsConfig.max_evidence_transitions
    l2: float = 1e-2
    curvature: float = CURVATURE

    def __post_init__(self) -> None:
        if self.iterations < 1 or self.episodes < 1:
            raise ValueError("iterations and episodes must be >= 1")
        LabelConfig(self.mode, self.last_n, self.window)  # raises on a bad mode / size
        ScriptedConfig(delay=self.delay, flip_rate=self.flip_rate)


@dataclass
class LabelSet:
    """The success model's training data: latents, actions and labels, growing."""

    latents: np.ndarray
    actions: np.ndarray
    labels: np.ndarray
    free: tuple[int, ...] = ()  # gp_dynamics.success.free_dims of the encoder's model

    def add(self, latents, actions, labels) -> None:
        self.latents = np.concatenate([self.latents, latents])
        self.actions = np.concatenate([self.actions, actions])
        self.labels = np.concatenate([self.labels, labels])

    def fit(self, config: ImproveConfig) -> SuccessModel:
        return fit_success(
            self.latents,
            self.actions,
            self.labels,
            l2=config.l2,
            curvature=config.curvature,
            free=self.free,
        )

    @property
    def counts(self) -> dict:
        solved = int(self.labels.sum())
        return {"solved": solved, "failed": int(len(self.labels) - solved)}


def labelled_episode(frames: list, labels, mode: str) -> tuple[np.ndarray, ...]:
    """(latents, actions, labels) of an episode's labelled frames, ``labels`` as (frame, 1 or
    0); in frame mode a frame the labeller did not mark counts as failed (a person presses only
    while it is solved)."""
    marks = np.full(len(frames), -1.0)
    for k, value in labels:
        if 0 <= k < len(frames):
            marks[k] = value
    if mode == "frame":
        marks[marks < 0] = 0.0
    keep = np.flatnonzero(marks >= 0)
    latents = np.stack([frames[k][0] for k in keep]) if len(keep) else np.zeros((0, 0))
    actions = np.stack([frames[k][1] for k in keep]) if len(keep) else np.zeros((0, 0))
    return latents, actions, marks[keep]


def episode_evidence(frames: list, episode: int, loaded: LoadedModel) -> Evidence:
    """The transitions an episode lived through (latent, action, next latent; reward zero)."""
    latents = torch.tensor(np.stack([f[0] for f in frames]), dtype=torch.float32)
    actions = torch.tensor(np.stack([f[1] for f in frames[:-1]]), dtype=torch.float32)
    live = LiveEpisode(
        episode,
        TASK_NAME,
        "standard",
        latents[:-1],
        actions,
        latents[1:],
        torch.zeros(len(actions)),
    )
    m = loaded.model
    return live_evidence(live, loaded.checkpoint_id, m.latent_dim, m.action_dim)


def improve(
    loaded: LoadedModel,
    labels: LabelSet,
    evidence: Evidence,
    cem: CEMConfig,
    config: ImproveConfig,
    posterior: str = "sparse",
    inducing_points: int = 384,
    method: str = "cem_ilqr",
    ilqr_iterations: int = 2,
    plan_budget: float | None = None,
    steps: int = TRIAL_STEPS,
    log=print,
    bag=None,
    value_gamma: float = GPDynamicsConfig.value_gamma,
) -> tuple[SuccessModel, list[dict]]:
    """Run the loop; returns the final success model and one record per iteration. ``bag``
    (a ``recording.offline.OfflineBag``): every episode is recorded there, frames, ground
    truth, efforts and the labels sent (no reward). ``value_gamma`` > 0: every iteration's
    snapshot carries the terminal value of its success model, fitted as gp_dynamics fits it
    on each evidence version (0: none)."""
    success = labels.fit(config)
    judge = ScriptedJudge(
        ScriptedConfig(delay=config.delay, flip_rate=config.flip_rate, seed=config.seed),
        config.mode,
    )
    label_config = LabelConfig(config.mode, config.last_n, config.window)
    evidence = without_rewards(evidence)
    history = []
    for iteration in range(config.iterations):
        started = time.monotonic()
        model = loaded.model
        dynamics = attach_value(
            LabelledMean(*mean_snapshots(model, evidence, posterior, inducing_points), success),
            evidence,
            value_gamma,
        )
        value_seconds = time.monotonic() - started
        if dynamics.value is not None:
            info = dynamics.value.info
            log(
                f"improve: iteration {iteration + 1}: terminal value gamma {value_gamma} on "
                f"{info['support_points']} evidence states, values {info['value_min']:.1f} to "
                f"{info['value_max']:.1f} ({info['seconds']:.1f} s)"
            )
        used = labels.counts
        trials, parts, new = [], [], {"solved": 0, "failed": 0}
        for m in range(config.episodes):
            index = iteration * config.episodes + m
            frames: list = []
            trial = run_trial(
                loaded,
                dynamics,
                cem,
                "standard",
                config.seed + index,
                steps,
                method=method,
                ilqr_iterations=ilqr_iterations,
                plan_budget=plan_budget,
                on_frame=lambda latent, action, state, image, frames=frames: frames.append(
                    (latent, action, state, image)
                ),
            )
            sent = replay_episode([f[2] for f in frames], DT, index, judge, Labeler(label_config))
            marked = [(round(lab.stamp_ns / 1e9 / DT), lab.label) for lab in sent]  # by frame
            if bag is not None:  # the episode as the live graph would have recorded it
                bag.write_episode(
                    index,
                    "standard",
                    np.stack([f[3] for f in frames]),
                    np.array([[f[2][0]] for f in frames]),
                    np.array([[f[2][1]] for f in frames]),
                    np.stack([f[1] for f in frames[:-1]]),
                    np.full(len(frames) - 1, np.nan),  # no dense reward is published
                    marked,
                )
            s, a, y = labelled_episode(frames, marked, config.mode)
            if len(y):
                labels.add(s, a, y)
                new["solved"] += int(y.sum())
                new["failed"] += int(len(y) - y.sum())
            if config.grow_evidence:
                parts.append(episode_evidence(frames, index, loaded))
            trials.append(trial)
            log(
                f"improve: iteration {iteration + 1} episode {m + 1}/{config.episodes} (seed "
                f"{config.seed + index}): true return {trial.total:.1f}, success {trial.success}, "
                f"labels {int(y.sum())} solved / {int(len(y) - y.sum())} failed"
            )
        record = {
            "iteration": iteration + 1,
            "labels_used": used,
            "evidence_transitions": evidence.transitions,
            "successes": int(sum(t.success for t in trials)),
            "episodes": len(trials),
            "mean_true_return": float(np.mean([t.total for t in trials])),
            "returns": [t.total for t in trials],
            "seeds": [t.seed for t in trials],
            "new_labels": new,
            "labels_late": judge.late,
            "labels_flipped": judge.flipped,
            "value_gamma": value_gamma,
            "snapshot_seconds": value_seconds,  # GP conditioning and the terminal value's fit
            "seconds": 0.0,
        }
        success = labels.fit(config)
        if parts:
            evidence, _ = grown(
                evidence, parts, config.max_evidence_transitions, loaded.checkpoint_id
            )
        record["seconds"] = time.monotonic() - started
        history.append(record)
        log(
            f"improve: iteration {iteration + 1}: {record['successes']}/{len(trials)} swing-ups, "
            f"mean true return {record['mean_true_return']:.1f} (planned on "
            f"{used['solved']} solved / {used['failed']} failed labels; "
            f"{record['seconds']:.0f} s)"
        )
    return success, history


def plot(history: list[dict], path: Path, where: str = "offline, scripted labeller") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = [h["iteration"] for h in history]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    axes[0].plot(it, [h["successes"] / h["episodes"] for h in history], "o-")
    axes[0].set(xlabel="iteration", ylabel="swing-up rate", ylim=(-0.05, 1.05))
    axes[1].plot(it, [h["mean_true_return"] for h in history], "o-", label="mean")
    for h in history:
        axes[1].scatter([h["iteration"]] * len(h["returns"]), h["returns"], s=8, c="grey")
    axes[1].set(xlabel="iteration", ylabel="true return (sim, evaluation only)")
    axes[2].plot(it, [h["labels_used"]["solved"] for h in history], "o-", label="solved")
    axes[2].plot(it, [h["labels_used"]["failed"] for h in history], "o-", label="failed")
    axes[2].set(xlabel="iteration", ylabel="labels planned on", yscale="log")
    axes[2].legend()
    from matplotlib.ticker import MaxNLocator

    for ax in axes:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # iterations are whole
    fig.suptitle(f"dlgpd improve: SOLAR loop ({where})")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def improve_config(args) -> ImproveConfig:
    """The loop's settings from `dlgpd improve`'s arguments (offline and live)."""
    return ImproveConfig(
        iterations=args.iterations,
        episodes=args.episodes,
        mode=args.mode,
        delay=args.delay,
        flip_rate=args.flip_rate,
        seed=args.seed,
        grow_evidence=args.grow_evidence,
        max_evidence_transitions=ImproveConfig.max_evidence_transitions
        if args.max_evidence_transitions is None
        else args.max_evidence_transitions,
        curvature=CURVATURE if args.curvature is None else args.curvature,
    )


def start_labels(loaded: LoadedModel, bags, unlabelled: str) -> LabelSet:
    """The labels the loop starts from (goal images, labelled exploration), on the frozen
    encoder's latents."""
    episodes = [e for bag in bags for e in load_episodes(bag).episodes]
    return LabelSet(
        *labelled_latents(loaded.model, episodes, unlabelled == "failed"),
        free=free_dims(loaded.model),
    )


def success_record(
    loaded: LoadedModel,
    label_bags,
    labels: LabelSet,
    config: ImproveConfig,
    success: SuccessModel,
    unlabelled: str,
    episodes_bag,
) -> dict:
    """``success.json`` of the loop (the format `train-reward` writes, usable by `evaluate`,
    `control` and gp_dynamics), with the loop's settings."""
    return {
        "format": "dlgpd-success/1",
        "model_checkpoint_id": loaded.checkpoint_id,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "command": " ".join(sys.argv),
        "source_bags": [{"path": str(b), "sha256": bag_digest(b)} for b in label_bags],
        "labels": labels.counts,
        "l2": config.l2,
        "curvature": config.curvature,
        "free_dims": list(labels.free),
        # how a reward swap refits it: the loop counts the unlabelled frames of its frame-mode
        # episodes as failed, and those of --labels as --unlabelled says
        "unlabelled": unlabelled,
        "episodes_bag": str(episodes_bag),
        "improve": dataclasses.asdict(config),
        "reward": "log p(f = 1 | s, a) (gp_dynamics.success)",
        "success_model": success.to_dict(),
    }


def run_improve(args) -> int:
    import argparse

    from dlgpd_bringup.evaluate_cmd import cem_config
    from planner.policies import PlannerConfig, labels_corners

    if args.live:
        from dlgpd_bringup.improve_live import run_improve_live

        return run_improve_live(args)
    if args.labeller != "scripted":
        raise ValueError(
            "offline `dlgpd improve` runs the scripted labeller (the simulator judges); a person "
            "labels through the live graph: `dlgpd improve --live --labeller keyboard` with "
            "`dlgpd label` in another terminal"
        )
    if args.realtime:
        raise ValueError("--realtime applies to --live (the live graph at 20 Hz)")
    config = improve_config(args)
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    loaded = load_model(args.model)
    model = loaded.model
    labels = start_labels(loaded, args.labels, args.unlabelled)
    pool = load_rollouts(args.evidence, model.network.resolution)
    evidence = build_evidence(
        model,
        select_rollouts(pool, args.max_rollouts, args.evidence_seed),
        checkpoint_id=loaded.checkpoint_id,
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(
        f"improve: model {args.model} ({loaded.checkpoint_id}); {labels.counts['solved']} solved "
        f"/ {labels.counts['failed']} failed labels from {args.labels}; evidence "
        f"{evidence.rollouts} rollouts of {args.evidence} (rewards zeroed); {config}",
        file=sys.stderr,
        flush=True,
    )
    cem = cem_config(
        argparse.Namespace(
            cem=args.cem,
            candidates=args.candidates,
            iterations=args.iterations_cem,
            horizon=args.horizon,
            corners=labels_corners(None, labels=True),  # the loop always plans on labels
        )
    )
    if args.ilqr_iterations is None:
        args.ilqr_iterations = PlannerConfig.ilqr_iterations
    if args.value_gamma is None:  # the live graph's default
        args.value_gamma = GPDynamicsConfig.value_gamma
    with OfflineBag(
        out / "episodes", DT, TASK_NAME, (JOINT_NAME,), "scripted"
    ) as bag:  # every controlled episode, as a recording: labels, frames, ground truth
        success, history = improve(
            loaded,
            labels,
            evidence,
            cem,
            config,
            args.posterior,
            args.inducing_points,
            args.method,
            args.ilqr_iterations,
            args.plan_budget or None,
            args.steps,
            log=lambda m: print(m, flush=True),
            bag=bag,
            value_gamma=args.value_gamma,
        )
    record = success_record(
        loaded, args.labels, labels, config, success, args.unlabelled, out / "episodes"
    )
    record["improve"]["iterations_run"] = len(history)
    (out / SUCCESS_FILE).write_text(json.dumps(record, indent=1))
    (out / "improve.json").write_text(
        json.dumps(
            {
                "config": dataclasses.asdict(config),
                "value_gamma": args.value_gamma,
                "iterations": history,
            },
            indent=1,
        )
    )
    plot(history, out / "improve.png")
    print(
        f"improve: wrote {out / SUCCESS_FILE}, {out / 'improve.json'}, {out / 'improve.png'} "
        f"and the episodes' bag {out / 'episodes'}"
    )
    return 0
