"""`dlgpd d2e`: Dream to Explore's loop (paper 001, Algorithm 1), offline in the ROS-free env.

Each iteration: ``model_updates`` world-model updates (iGMM-VAE + recurrent GP, the paper's
chunked update) on the replay; ``policy_updates`` actor-critic updates in imagination on the
RGP's closed-form means from encoded replay states (continuing the previous iteration's actor
and critic); one real episode collected by the actor's own stochastic actions (D2E acts with
its sampled policy), appended to the replay; and a trial of the deterministic actor from the
evaluation start, whose return is the learning curve's point. The replay starts from the
``--bags`` (random exploration, as D2E's initial random episodes). The learning curve (real
environment steps vs return, as the paper's figures) is written after every iteration
(``curve.json``, ``curve.png``), the world model and the policy at the end: the last
iteration's, or with ``select_trials`` N the iteration whose deterministic actor did best in N
more real trials from starts of their own (``select_seed`` on; they count as real steps). With
``--init-policy`` and selection, the given actor on the given world model is iteration 0, a
candidate like the others, so the loop keeps nothing that did worse in its trials than what it
was given.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import functools
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from gp_dynamics import d2e
from gp_dynamics.d2e_control import encoded_states
from gp_dynamics.data import Rollouts, bag_digest, from_episodes, load_rollouts
from gp_dynamics.rgp import RGPMean

from dlgpd_bringup.evaluation import TRIAL_STEPS, run_d2e_trial
from dlgpd_bringup.policy_cmd import initial_policy
from planner.actor import (
    ActorConfig,
    PolicyRuntime,
    TrainedPolicy,
    load_policy,
    save_policy,
    train_policy,
)
from planner.cem import CEMConfig
from recording.dataset import Episode
from sim_bridge.tasks import task_of_record


@dataclass(frozen=True)
class LoopConfig:
    iterations: int
    model_updates: int = 100  # the paper's update steps per iteration
    policy_updates: int = 300
    episode_steps: int = TRIAL_STEPS
    start_states: int = 200  # replay rollouts the actor imagines from (drawn each iteration)
    # share of the world model's chunks and of the actor's start rollouts drawn from the loop's
    # own episodes (0: uniform over the whole replay, the paper's; its replay starts from a few
    # seed episodes, ours from the bags' hundreds, where a collected episode is one in ~100)
    collected_share: float = 0.0
    # 0: keep the last iteration's world model and policy; N: after each iteration N more
    # deterministic trials from starts select_seed + k (none of the evaluation's or the
    # collected episodes' starts), and the iteration with the best mean return is kept
    select_trials: int = 0
    select_seed: int = 5000
    seed: int = 0

    def collect_seed(self, iteration: int) -> int:
        """The seed of iteration ``iteration``'s actor-critic noise, collected episode's start
        and sampled actions."""
        return self.seed * 1000 + iteration

    def __post_init__(self) -> None:
        for name in ("iterations", "model_updates", "policy_updates", "start_states"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.select_trials < 0:
            raise ValueError(f"select_trials must be >= 0, got {self.select_trials}")
        selecting = range(self.select_seed, self.select_seed + self.select_trials)
        collecting = range(self.collect_seed(1), self.collect_seed(self.iterations) + 1)
        if set(selecting) & set(collecting):
            raise ValueError(
                f"the selection trials' starts {selecting.start}..{selecting.stop - 1} overlap "
                f"the collected episodes' {collecting.start}..{collecting.stop - 1} (seed "
                f"{self.seed}); choose another select_seed"
            )
        if not 0.0 <= self.collected_share <= 1.0:
            raise ValueError(f"collected_share must be in [0, 1], got {self.collected_share}")
        if self.episode_steps < 30:
            raise ValueError(
                f"episode_steps must be >= 30 (one 28-transition window), got {self.episode_steps}"
            )


class _Sampling:
    """The torch actor as a policy that samples (exploration: D2E acts with its stochastic
    policy), seeded."""

    def __init__(self, trained: TrainedPolicy, seed: int) -> None:
        self.actor = trained.actor
        self.generator = torch.Generator().manual_seed(seed)

    def act(self, state: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            z = torch.as_tensor(state, dtype=torch.float32)[None]
            return self.actor.sample(z, self.generator)[0][0].double().numpy()


class _Steps:
    """``run_d2e_trial``'s ``on_step``: keeps each step's frame, action and reward."""

    def __init__(self) -> None:
        self.images, self.actions, self.rewards = [], [], []

    def __call__(self, image, state, action, reward) -> None:
        self.images.append(image)
        self.actions.append(action)
        self.rewards.append(reward)


def episode_of_trial(
    images, actions, rewards, task: str, variant: str, index: int, state_width: int
) -> Episode:
    """A collected trial as a recorded episode (``recording.dataset.Episode``): step k's frame
    i_k, the action a_k applied after it and its reward r_k = r(s_k, a_k); S steps give S - 2
    transitions (a_0 is the first action, the last step's action has no next frame pair). The
    ground truth is not kept: NaN states ``state_width`` wide (the replay's)."""
    frames = np.stack(images)
    s = len(frames)
    return Episode(
        bag="d2e-loop",
        episode=index,
        task=task,
        variant=variant,
        frames=frames,
        actions=np.asarray(actions[1 : s - 1], dtype=np.float64).reshape(s - 2, -1),
        rewards=np.asarray(rewards[1 : s - 1], dtype=np.float64),
        states=np.full((s, state_width), np.nan),
        stamps=np.arange(s, dtype=np.int64),
        first_action=np.asarray(actions[0], dtype=np.float64).reshape(-1),
    )


def concat(a: Rollouts, b: Rollouts) -> Rollouts:
    """The rollouts of ``a`` then ``b`` (same resolution, window, action size and joints)."""
    return Rollouts(
        torch.cat([a.frames, b.frames]),
        torch.cat([a.actions, b.actions]),
        torch.cat([a.rewards, b.rewards]),
        torch.cat([a.states, b.states]),
        a.variants + b.variants,
        a.sources + [s for s in b.sources if s not in a.sources],
        a.dropped,
        a.source_episodes + b.source_episodes,
    )


def _start_rollouts(
    replay: Rollouts, collected: Rollouts | None, config: LoopConfig, g: torch.Generator
) -> Rollouts:
    """The rollouts the actor imagines from: ``start_states`` of the replay, drawn anew, a
    ``collected_share`` of them (at most all) from the loop's own episodes."""
    own = 0
    if collected is not None and config.collected_share:
        own = min(collected.episodes, round(config.collected_share * config.start_states))
    pick = torch.randperm(replay.episodes, generator=g)[: config.start_states - own]
    chosen = replay.subset(pick.tolist())
    if own:
        mine = torch.randperm(collected.episodes, generator=g)[:own]
        chosen = concat(chosen, collected.subset(mine.tolist()))
    return chosen


def _judge(
    model: d2e.D2EModel,
    mean: RGPMean,
    trained: TrainedPolicy,
    cem: CEMConfig,
    config: LoopConfig,
    task: str,
    label: str,
    eval_seed: int,
) -> tuple:
    """``trained``'s deterministic actor on ``model`` and its RGP means ``mean``: the curve's
    trial from ``eval_seed`` and the ``select_trials`` selection trials."""
    trial = functools.partial(
        run_d2e_trial,
        model,
        mean,
        "policy",
        cem,
        "standard",
        steps=config.episode_steps,
        task=task,
        policy=PolicyRuntime.of(trained, label),
    )
    return trial(eval_seed), [trial(config.select_seed + j) for j in range(config.select_trials)]


def _selected(point: dict, selection: list, best: tuple | None, iteration: int, model, trained):
    """Record ``selection``'s trials in ``point``; the new best (score, iteration, model state,
    policy) when this iteration scores at least ``best``'s (a tie goes to the later one)."""
    score = float(np.mean([t.total for t in selection]))
    point["selection_return"] = score
    point["selection_solved"] = sum(bool(t.success) for t in selection)
    if best is None or score >= best[0]:
        return score, iteration, copy.deepcopy(model.state_dict()), copy.deepcopy(trained)
    return best


def _plot(
    path: Path, curve: list[dict], steps_per_episode: int, selected: int | None = None
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    steps = [c["env_steps"] for c in curve]
    ax.plot(steps, [c["eval_return"] for c in curve], "o-", label="deterministic actor (trial)")
    ax.plot(
        steps,
        [np.nan if c["collected_return"] is None else c["collected_return"] for c in curve],
        "x--",
        alpha=0.7,
        label="collected episode (sampled actions)",
    )
    if any("selection_return" in c for c in curve):
        ax.plot(
            steps,
            [c["selection_return"] for c in curve],
            "s:",
            alpha=0.7,
            label="selection trials (mean)",
        )
    if selected is not None:
        (chosen,) = [c for c in curve if c["iteration"] == selected]
        ax.plot(
            [chosen["env_steps"]],
            [chosen.get("selection_return", chosen["eval_return"])],
            "*",
            markersize=16,
            color="gold",
            markeredgecolor="k",
            label=f"kept: iteration {selected}",
        )
    ax.set_xlabel("real environment steps (incl. the initial bags)")
    ax.set_ylabel(f"return of a {steps_per_episode}-step swing-up")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax.set_title(path.parent.name + ": Dream to Explore loop")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run_d2e_loop(args: argparse.Namespace) -> int:
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    config = LoopConfig(
        iterations=args.iterations,
        model_updates=args.model_updates,
        policy_updates=args.policy_updates,
        episode_steps=args.steps,
        seed=args.seed,
        collected_share=args.collected_share,
        select_trials=args.select_trials,
        **({} if args.select_seed is None else {"select_seed": args.select_seed}),
    )
    out = Path(args.out)
    if out.exists() and any(out.iterdir()) and not args.force:
        raise FileExistsError(f"{out} exists; pass --force to overwrite it")
    out.mkdir(parents=True, exist_ok=True)
    model, record = d2e.load_model(args.init)
    model.train()
    task = task_of_record(record)
    replay = load_rollouts(args.bags, model.network.resolution, task=task.name)
    real_steps = replay.transitions + 2 * replay.episodes  # frames the bags' episodes lived
    opt = d2e.optimiser(model)
    g = torch.Generator().manual_seed(config.seed)
    actor_config = dataclasses.replace(
        ActorConfig(),
        updates=config.policy_updates,
        seed=config.seed,
        eval_every=config.policy_updates,
    )
    bound, k = task.action_bound, model.action_dim
    cem = CEMConfig(action_low=-bound, action_high=bound)
    # the actor of --init-policy, continued (checked against --init's latent space), or none
    trained: TrainedPolicy | None = initial_policy(args, record["checkpoint_id"], "d2e")
    seeded = replay.episodes  # the replay's rollouts from the bags; the loop's own follow them
    curve: list[dict] = []
    best: tuple[float, int, dict, TrainedPolicy] | None = None  # (score, iteration, model, policy)
    print(
        f"d2e: {config.iterations} iterations of {config.model_updates} world-model and "
        f"{config.policy_updates} actor-critic updates and one {config.episode_steps}-step "
        f"episode; init {args.init} ({record['checkpoint_id']})"
        f"{', policy ' + str(args.init_policy) if args.init_policy else ''}, replay {replay.episodes} "
        f"rollouts of {list(map(str, args.bags))}",
        flush=True,
    )
    started = time.monotonic()
    if trained is not None and config.select_trials:  # iteration 0: what the loop was given
        model.eval()
        evaluated, selection = _judge(
            model, RGPMean(model.dynamics), trained, cem, config, task.name, "iteration0",
            args.eval_seed,
        )  # fmt: skip
        real_steps += config.select_trials * config.episode_steps
        model.train()
        point = {
            "iteration": 0,
            "env_steps": real_steps,
            "collected_return": None,
            "eval_return": evaluated.total,
            "eval_success": evaluated.success,
            "imagined_return": (trained.history or [{}])[-1].get("imagined_return"),
            "reconstruction": None,
            "transition_elbo": None,
            "replay_rollouts": replay.episodes,
            "seconds": time.monotonic() - started,
        }
        best = _selected(point, selection, best, 0, model, trained)
        curve.append(point)
        print(
            f"  iteration 0 (--init-policy on --init): trial return {evaluated.total:8.1f} "
            f"({'solved' if evaluated.success else 'not solved'}), selection "
            f"{point['selection_return']:8.1f} ({point['selection_solved']}/"
            f"{config.select_trials} solved)",
            flush=True,
        )
    for it in range(1, config.iterations + 1):
        t0 = time.monotonic()
        share = config.collected_share
        own = replay.subset(list(range(seeded, replay.episodes))) if it > 1 else None
        parts = [
            d2e.update(model, opt, replay, g, own, share) for _ in range(config.model_updates)
        ]
        model.eval()
        mean = RGPMean(model.dynamics)
        starts = encoded_states(model, _start_rollouts(replay, own, config, g))
        trained = train_policy(  # each iteration's imagination draws its own noise
            mean.imagine,
            starts,
            [-bound] * k,
            [bound] * k,
            dataclasses.replace(actor_config, seed=config.collect_seed(it)),
            init=trained,
        )
        steps = _Steps()
        seed = config.collect_seed(it)
        collected = run_d2e_trial(
            model,
            mean,
            "policy",
            cem,
            "standard",
            seed,
            config.episode_steps,
            task.name,
            policy=_Sampling(trained, seed),
            on_step=steps,
        )
        episode = episode_of_trial(
            steps.images,
            steps.actions,
            steps.rewards,
            task.name,
            "standard",
            it,
            replay.states.shape[-1],
        )
        replay = concat(replay, from_episodes([episode], model.network.resolution, ["d2e-loop"]))
        real_steps += len(steps.images)
        evaluated, selection = _judge(
            model, mean, trained, cem, config, task.name, f"iteration{it}", args.eval_seed
        )
        real_steps += config.select_trials * config.episode_steps
        model.train()
        point = {
            "iteration": it,
            "env_steps": real_steps,
            "collected_return": collected.total,
            "eval_return": evaluated.total,
            "eval_success": evaluated.success,
            "imagined_return": trained.history[-1]["imagined_return"],
            "reconstruction": float(np.mean([p["reconstruction"] for p in parts])),
            "transition_elbo": float(np.mean([p["transition_elbo"] for p in parts])),
            "replay_rollouts": replay.episodes,
            "seconds": time.monotonic() - t0,
        }
        if selection:
            best = _selected(point, selection, best, it, model, trained)
        curve.append(point)
        kept = best[1] if best is not None else None
        (out / "curve.json").write_text(
            json.dumps(
                {"config": dataclasses.asdict(config), "curve": curve, "selected_iteration": kept},
                indent=2,
            )
        )
        _plot(out / "curve.png", curve, config.episode_steps, kept)
        chosen = (
            f", selection {point['selection_return']:8.1f} ({point['selection_solved']}/"
            f"{config.select_trials} solved)"
            if selection
            else ""
        )
        print(
            f"  iteration {it}: {real_steps} real steps, trial return {evaluated.total:8.1f} "
            f"({'solved' if evaluated.success else 'not solved'}), collected "
            f"{collected.total:8.1f}, imagined {point['imagined_return']:8.1f}, reconstruction "
            f"{point['reconstruction']:.1f}{chosen} ({point['seconds']:.0f} s)",
            flush=True,
        )
    kept = config.iterations
    if best is not None:  # the selected iteration's world model and its policy, together
        _, kept, state, trained = best
        model.load_state_dict(state)
    model.eval()
    checkpoint = d2e.save_model(
        model,
        out / "model",
        {
            "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "command": "./dlgpd d2e " + " ".join(_command(args)),
            "init": {
                "model": str(args.init),
                "checkpoint_id": record["checkpoint_id"],
                "policy": str(args.init_policy) if args.init_policy else None,
            },
            "task": task.name,
            "source_bags": [{"path": str(b), "sha256": bag_digest(b)} for b in args.bags],
            "loop": dataclasses.asdict(config),
            "updates": record.get("updates", 0) + kept * config.model_updates,
            "collected_episodes": config.iterations,
            "kept_iteration": kept,
            "duration_s": time.monotonic() - started,
        },
    )
    saved = save_policy(
        out / "policy",
        trained,
        {
            "checkpoint_id": checkpoint,
            "model": str(out / "model"),
            "family": "d2e",
            "task": task.name,
            "state": "lag-stacked (z_t .. z_t-L+1, a_t-1 .. a_t-L+1)",
            "lag": model.config.rgp.lag,
            "config": dataclasses.asdict(actor_config),
            "reward": "dense",
            "loop": "dlgpd d2e",
            "kept_iteration": kept,
        },
    )
    load_policy(out / "policy", checkpoint)  # what was written reads back
    print(
        f"d2e: done in {(time.monotonic() - started) / 60:.1f} min, kept iteration {kept}"
        f"{' (best selection return)' if best is not None else ''}: model {out / 'model'} "
        f"({checkpoint}), policy {out / 'policy.safetensors'} ({saved['policy_id']}), learning "
        f"curve {out / 'curve.png'}"
    )
    return 0


def _command(args) -> list[str]:
    parts = ["--init", str(args.init), "--bags", *map(str, args.bags), "--out", str(args.out)]
    if args.init_policy:
        parts += ["--init-policy", str(args.init_policy)]
    if args.select_seed is not None:
        parts += ["--select-seed", str(args.select_seed)]
    for flag in (
        "iterations",
        "model_updates",
        "policy_updates",
        "steps",
        "seed",
        "eval_seed",
        "collected_share",
        "select_trials",
    ):
        parts += ["--" + flag.replace("_", "-"), str(getattr(args, flag))]
    return parts
