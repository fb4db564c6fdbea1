"""The `dlgpd` command line: run graphs, explore, inspect and recover bags."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

from planner.policies import DEADLINE_MARGIN, PlannerConfig


def _cmd_up(args: argparse.Namespace) -> int:
    from dlgpd_bringup.graphs import graph_path
    from dlgpd_bringup.launcher import Launcher, load_graph

    graph = load_graph(graph_path(args.graph))
    if args.domain_id is not None:
        os.environ["ROS_DOMAIN_ID"] = str(args.domain_id)
    log_dir = args.log_dir or f"log/dlgpd/{time.strftime('%Y%m%d-%H%M%S')}"
    launcher = Launcher(graph, log_dir, namespace=args.namespace)
    stop = threading.Event()

    def on_signal(signum, _frame) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    env = launcher.env
    print(
        f"dlgpd up: {len(graph.nodes)} nodes, namespace '{launcher.namespace or '/'}', "
        f"ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}, "
        f"ROS_AUTOMATIC_DISCOVERY_RANGE={env['ROS_AUTOMATIC_DISCOVERY_RANGE']}, logs in {log_dir}",
        flush=True,
    )
    launcher.start()
    while not stop.is_set():
        if launcher.wait(timeout=0.2):
            print("dlgpd up: every node has exited", flush=True)
            break
    codes = launcher.stop()
    print(f"dlgpd up: stopped {codes}", flush=True)
    return 0


def _cmd_explore(args: argparse.Namespace) -> int:
    from dlgpd_bringup.explore import explore
    from recording.info import bag_info, format_info

    result = explore(
        args.episodes,
        args.bag,
        variant=args.variant,
        seed=args.seed,
        namespace=args.namespace,
        verbose=args.verbose,
        domain_id=args.domain_id,
        goal_images=args.goal_images,
        task=args.task,
        goal_episodes=args.goal_episodes,
    )
    rate = result.transitions / result.seconds if result.seconds > 0 else float("nan")
    print(
        f"explore: {result.episodes} episodes, {result.transitions} transitions in "
        f"{result.seconds:.2f} s ({rate:.0f} transitions/s; {result.wall_seconds:.1f} s with "
        f"start-up and shutdown), command timeouts "
        f"{result.command_timeouts}, bag {result.bag}"
        + (
            f"; {result.goal_episodes} goal episodes, {result.goal_images} frames labelled solved"
            if args.goal_images
            else f"; {result.goal_episodes} of them from the goal"
            if args.goal_episodes
            else ""
        )
    )
    if args.json:
        Path(args.json).write_text(json.dumps(result.__dict__ | {"transitions_per_s": rate}))
    if args.info:
        print(format_info(bag_info(result.bag)))
    if result.recorder_missing:
        print(
            f"dlgpd explore: error: the bag misses {result.recorder_missing} frames/steps",
            file=sys.stderr,
        )
        return 1
    return 0 if result.recorder_exit in (0, None) else 1


def _cmd_bag_info(args: argparse.Namespace) -> int:
    from recording.info import bag_info, dump_yaml, format_info

    info = bag_info(args.bag)
    print(dump_yaml(info) if args.yaml else format_info(info))
    return 0


def _model_and_evidence_args(parser: argparse.ArgumentParser) -> None:
    """--model and the evidence draw, as evaluate and train-policy share them."""
    parser.add_argument("--model", required=True, help="model folder")
    parser.add_argument("--evidence", nargs="+", required=True, help="evidence bag directories")
    parser.add_argument("--max-rollouts", type=int, default=50, help="evidence rollouts (0 = all)")
    parser.add_argument(
        "--evidence-seed",
        type=int,
        default=-1,
        help="draw the rollouts at random with this seed (-1: the first N)",
    )


def _cmd_train_policy(args: argparse.Namespace) -> int:
    from dlgpd_bringup.d2e_cmd import model_family, run_train_policy_d2e
    from dlgpd_bringup.policy_cmd import run_train_policy

    if model_family(args.model) == "d2e":
        return run_train_policy_d2e(args)
    return run_train_policy(args)


def _cmd_d2e(args: argparse.Namespace) -> int:
    from dlgpd_bringup.d2e_loop import run_d2e_loop

    return run_d2e_loop(args)


def _cmd_train_reward(args: argparse.Namespace) -> int:
    from dlgpd_bringup.reward_cmd import run_train_reward

    return run_train_reward(args)


def _cmd_improve(args: argparse.Namespace) -> int:
    from dlgpd_bringup.improve import run_improve

    return run_improve(args)


def _cmd_label(args: argparse.Namespace) -> int:
    from dlgpd_bringup.control import prepare_environment
    from dlgpd_bringup.launcher import find_executable

    prepare_environment(args.domain_id)
    exe = find_executable("labeler", "labeler", dict(os.environ))
    command = [exe, "--ros-args", "-p", f"mode:={args.mode}", "-p", f"last_n:={args.last_n}"]
    command += ["-p", f"window:={args.window}"]
    if args.namespace:
        command += ["-r", f"__ns:=/{args.namespace.strip('/')}"]
    os.execv(exe, command)  # this terminal becomes the labeller's
    return 0


def _cmd_bag_play(args: argparse.Namespace) -> int:
    from dlgpd_bringup.play_cmd import run_play

    return run_play(args)


def _cmd_bag_diff(args: argparse.Namespace) -> int:
    from recording.diff import diff_topic

    report = diff_topic(args.a, args.b, args.topic)
    print(
        f"diff {report.topic}: {report.count_a} messages in A, {report.count_b} in B, "
        f"{report.matched} matched by stamp, {report.only_a} only in A, {report.only_b} only in B"
        + (f", repeated stamps {dict(report.duplicates)} (last kept)" if report.duplicates else "")
    )
    for name, worst in report.max_abs.items():
        if not name.startswith("header."):
            print(f"  {name}: max |A - B| = {worst:.3g}")
    for name, count in {**report.unequal, **report.shape_mismatch}.items():
        print(f"  {name}: differs in {count} messages")
    same = report.same(args.tolerance, tuple(args.ignore))
    print(f"diff: {'same' if same else 'DIFFERENT'} (tolerance {args.tolerance})")
    return 0 if same else 1


def _cmd_bag_recover(args: argparse.Namespace) -> int:
    from recording.bag import recover

    report = recover(args.bag)
    for f in report.files:
        state = "complete" if f.complete else f"recovered ({f.error or 'no footer'})"
        print(f"{Path(f.path).name}: {f.messages} messages, {state}")
    print(
        f"recover: {report.messages} messages; rewrote {report.rewritten or 'nothing'}; "
        f"metadata.yaml written"
    )
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from dlgpd_bringup.train_cmd import run_training

    run_training(args)
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from dlgpd_bringup.d2e_cmd import model_family, run_evaluation_d2e
    from dlgpd_bringup.evaluate_cmd import run_evaluation

    if model_family(args.model) == "d2e":
        return run_evaluation_d2e(args)
    return run_evaluation(args)


def _cmd_judge(args: argparse.Namespace) -> int:
    from dlgpd_bringup.judge_cmd import run_judge

    return run_judge(args)


def _cmd_report(args: argparse.Namespace) -> int:
    from dlgpd_bringup.report import run_report

    return run_report(args)


def _cmd_train_neural(args: argparse.Namespace) -> int:
    from dlgpd_bringup.neural_cmd import run_train_neural

    return run_train_neural(args)


def _cmd_yardstick(args: argparse.Namespace) -> int:
    from dlgpd_bringup.yardstick import run_yardstick

    return run_yardstick(args)


def _cmd_control(args: argparse.Namespace) -> int:
    from dlgpd_bringup.control import control

    return control(args)


def _cmd_trials(args: argparse.Namespace) -> int:
    from dlgpd_bringup.control import trials

    return trials(args)


def _cmd_swap(args: argparse.Namespace) -> int:
    from dlgpd_bringup.control import swap_evidence

    return swap_evidence(args)


def _graph_client_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--namespace", default="", help="namespace of the running graph")
    p.add_argument(
        "--domain-id",
        type=int,
        default=None,
        help="ROS_DOMAIN_ID of the graph (default: $ROS_DOMAIN_ID, else 42 like `dlgpd control`)",
    )


def _label_args(p: argparse.ArgumentParser, prefix: str) -> None:
    """The scripted labeller's mode, delay and flip rate as ``{prefix}mode``, ``{prefix}delay``,
    ``{prefix}flip-rate`` (`control --label-*`, `improve --*`); defaults: the SOLAR
    experiments' stand-in person, labeler.scripted.EXPERIMENT."""
    from labeler.scripted import EXPERIMENT, EXPERIMENT_MODE

    p.add_argument(
        f"{prefix}mode", choices=["episode", "frame"], default=EXPERIMENT_MODE, help="label mode"
    )
    p.add_argument(
        f"{prefix}delay", type=float, default=EXPERIMENT.delay, help="labeller reaction delay (s)"
    )
    p.add_argument(
        f"{prefix}flip-rate",
        type=float,
        default=EXPERIMENT.flip_rate,
        help="labels flipped (fraction)",
    )


NOISE_BETA_HELP = (
    "override the CEM noise exponent beta (1/f^beta sampling noise; the planner's default 2 is "
    "smooth, 0 white: white held the frame-code models' top better at horizon 30, README)"
)
CORNERS_HELP = (
    "CEM: score the action box's corners held for the horizon too (default: on when planning on "
    "labels, --success-model; otherwise off)"
)
LIVE = PlannerConfig()  # the live planner's defaults, quoted in help texts


def _planner_override_args(parser) -> None:
    """The planner settings `control` and `evaluate` both override (default: the planner's)."""
    parser.add_argument("--horizon", type=int, default=None, help="override the planning horizon")
    parser.add_argument("--candidates", type=int, default=None, help="override CEM candidates")
    parser.add_argument("--iterations", type=int, default=None, help="override CEM iterations")
    parser.add_argument("--noise-beta", type=float, default=None, help=NOISE_BETA_HELP)
    parser.add_argument(
        "--corners", action=argparse.BooleanOptionalAction, default=None, help=CORNERS_HELP
    )
    parser.add_argument(
        "--coast-steps",
        type=int,
        default=None,
        help="steps at zero action predicted after each plan's horizon, rewards added "
        "(default: the planner's)",
    )
    parser.add_argument("--value-along", type=float, default=None, help=VALUE_ALONG_HELP)
    parser.add_argument("--value-support", type=float, default=None, help=VALUE_SUPPORT_HELP)
    parser.add_argument(
        "--plan-ahead", action=argparse.BooleanOptionalAction, default=None, help=PLAN_AHEAD_HELP
    )
    parser.add_argument("--ahead-radius", type=float, default=None, help=AHEAD_RADIUS_HELP)


def _add_control_parsers(sub) -> None:
    co = sub.add_parser(
        "control",
        help="swing-up trials through the live node graph (recorded)",
        description="Run sim_bridge, latent_encoder, gp_dynamics, planner (CEM) and recorder, "
        "then K swing-up trials; print per-episode return, success and latency.",
    )
    co.add_argument("--model", default="models/pendulum", help="model folder")
    co.add_argument(
        "--evidence", nargs="+", default=["bags/pendulum_evidence"], help="evidence bags"
    )
    co.add_argument("--bag-root", default="bags", help="gp_dynamics' bag root (swaps stay inside)")
    co.add_argument("--max-rollouts", type=int, default=50, help="evidence rollouts (0 = all)")
    co.add_argument(
        "--evidence-seed", type=int, default=-1, help="random evidence draw (-1: the first N)"
    )
    co.add_argument("--variant", default="standard", help="pendulum variant of the trials")
    co.add_argument("--episodes", type=int, default=3, help="number of trials")
    co.add_argument("--seed", type=int, default=0, help="start-state seed of the first trial")
    co.add_argument("--steps", type=int, default=150, help="planned steps per trial")
    co.add_argument("--realtime", action="store_true", help="20 Hz wall clock instead of lockstep")
    co.add_argument("--bag", default=None, help="output bag (default bags/control-TIME)")
    co.add_argument("--json", default=None, help="write the per-episode record here")
    co.add_argument("--posterior", default="sparse", choices=["sparse", "exact"])
    co.add_argument(
        "--inducing-points", type=int, default=None, help="at most N per GP (gp_dynamics default)"
    )
    _planner_override_args(co)
    co.add_argument(
        "--plan-budget",
        type=float,
        default=None,
        help="override the planner's plan_budget (seconds of planning per control step; "
        "0: no budget)",
    )
    co.add_argument(
        "--budget-quantile",
        type=float,
        default=None,
        help="override the planner's budget_quantile (> 0: plan_budget bounds whole plans)",
    )
    co.add_argument(
        "--rollout-workers",
        type=int,
        default=None,
        help="worker processes scoring a share of CEM's candidates on the other cores "
        "(default: the planner's rollout_workers)",
    )
    co.add_argument(
        "--deadline",
        type=float,
        default=None,
        help="override the planner's deadline (seconds from a frame's tick to its command; "
        f"with --realtime the default is the sim's period minus {DEADLINE_MARGIN * 1e3:.0f} ms; "
        "0: off)",
    )
    co.add_argument(
        "--value-gamma",
        type=float,
        default=None,
        help="override gp_dynamics' terminal value discount (0: no terminal value)",
    )
    co.add_argument(
        "--refit-steps",
        type=int,
        default=None,
        metavar="N",
        help="gp_dynamics refits the GPs' hyperparameters on the start evidence in N Adam "
        "steps before it goes out (its refit_steps; a few seconds at 50 rollouts; default 0: "
        "the trained ones)",
    )
    co.add_argument("--threads", type=int, default=1, help="planner torch threads")
    co.add_argument(
        "--method",
        default=None,
        choices=["cem", "ilqr", "cem_ilqr", "policy"],
        help="the planner's method at start (default cem_ilqr; changeable while running: "
        "planner parameter 'method'; policy needs --policy)",
    )
    co.add_argument(
        "--policy",
        default=None,
        help="a policy file (dlgpd train-policy) loaded by the planner, for method policy",
    )
    co.add_argument("--graph", default="control", help="graph YAML (default: the shipped one)")
    co.add_argument("--log-dir", default=None, help="per-node logs (default bags/logs/BAGNAME)")
    co.add_argument("--start-timeout", type=float, default=120.0, help="seconds to get ready")
    co.add_argument("--serve", action="store_true", help="keep the graph running after the trials")
    co.add_argument(
        "--grow-evidence",
        action="store_true",
        help="after each trial, append the episode just lived through to the GP evidence "
        "(online growth; the next trial plans on it)",
    )
    co.add_argument(
        "--max-evidence-transitions",
        type=int,
        default=None,
        help="gp_dynamics keeps at most this many evidence transitions when growing (oldest "
        "leave first; default 5600)",
    )
    co.add_argument(
        "--success-model",
        default=None,
        metavar="SUCCESS_JSON",
        help="reward labels (SOLAR): gp_dynamics gives the planner this success model instead "
        "of the reward GP, and the sim publishes no reward (the trials' true returns come from "
        "the ground truth)",
    )
    co.add_argument(
        "--labeller",
        default=None,
        choices=["scripted", "keyboard"],
        help="sparse labels of the trials, recorded: scripted (a labeller node judges the "
        "ground truth, standing in for a person) or keyboard (the trials wait until a person "
        "runs `dlgpd label` in another terminal)",
    )
    _label_args(co, "--label-")
    co.add_argument(
        "--labeller-timeout",
        type=float,
        default=600.0,
        help="seconds to wait for the labeller (keyboard: for the person to start it)",
    )
    co.add_argument("--verbose", action="store_true", help="show the nodes' output")
    _graph_client_args(co)
    co.set_defaults(func=_cmd_control)

    tr = sub.add_parser(
        "trials",
        help="swing-up trials against a running control graph",
        description="Reset the running sim K times and report returns (see control --serve).",
    )
    tr.add_argument("--variant", default="", help="switch the sim to this variant first")
    tr.add_argument("--episodes", type=int, default=3, help="number of trials")
    tr.add_argument("--seed", type=int, default=0, help="start-state seed of the first trial")
    tr.add_argument("--json", default=None, help="write the per-episode record here")
    tr.add_argument("--start-timeout", type=float, default=30.0, help="seconds to find the graph")
    _graph_client_args(tr)
    tr.set_defaults(func=_cmd_trials)

    sw = sub.add_parser(
        "swap-evidence",
        help="replace gp_dynamics' evidence while the graph runs",
        description="Call gp_dynamics/swap_evidence. Paths are relative to gp_dynamics' bag "
        "root. Exit 0 on success; on failure the old evidence stays in force.",
    )
    sw.add_argument("--bags", nargs="+", required=True, help="bags relative to the bag root")
    sw.add_argument("--max-rollouts", type=int, default=0, help="rollouts to use (0 = all)")
    sw.add_argument(
        "--model", default="both", choices=["both", "transition", "reward"], help="which GPs"
    )
    sw.add_argument(
        "--refit-steps",
        type=int,
        default=0,
        metavar="N",
        help="refit the GPs' hyperparameters on the new evidence in N Adam steps before it goes "
        "out (seconds; the old evidence stays in force meanwhile); 0: the trained ones",
    )
    sw.add_argument("--timeout", type=float, default=300.0, help="seconds to wait for the answer")
    _graph_client_args(sw)
    sw.set_defaults(func=_cmd_swap)


VALUE_SUPPORT_HELP = (
    "plan without the terminal value where its support at the start (kernel mass of the "
    "evidence states near it) is below this (default: the planner's; 0 = always use it)"
)
PLAN_AHEAD_HELP = (
    "plan each next step ahead, right after its command, from the predicted next latent; the "
    "next latent then gets the prepared action plus a feedback correction, without a plan "
    "between frame and command (default: the planner's plan_ahead)"
)
AHEAD_RADIUS_HELP = (
    "with --plan-ahead: a latent farther than this from its prediction (latent units) is "
    "planned from itself (default: the planner's ahead_radius)"
)
VALUE_ALONG_HELP = (
    "weight of the terminal value at a plan's intermediate states (mean over them) in its "
    "return: reaching better states sooner counts (default: the planner's; 0 = off)"
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dlgpd",
        description="Image-based pendulum control with deep latent GP dynamics (ROS 2 graph).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    up = sub.add_parser(
        "up",
        help="run a node graph from a YAML file until Ctrl-C",
        description="Start every node of GRAPH as its own process.",
    )
    up.add_argument(
        "graph", help="graph YAML file, or a shipped graph name (explore, random_realtime)"
    )
    up.add_argument("--namespace", default=None, help="namespace for the whole graph")
    up.add_argument(
        "--domain-id",
        type=int,
        default=None,
        help="ROS_DOMAIN_ID (default: the environment's, else 42)",
    )
    up.add_argument("--log-dir", default=None, help="per-node log files (default log/dlgpd/TIME)")
    up.set_defaults(func=_cmd_up)

    ex = sub.add_parser(
        "explore",
        help="record random-exploration episodes into a bag",
        description="Run sim_bridge, the random planner and the recorder in "
        "lockstep; each episode has 30 frames (28 transitions).",
    )
    ex.add_argument("--episodes", type=int, required=True, help="number of episodes")
    ex.add_argument("--bag", required=True, help="output bag directory, e.g. bags/explore")
    ex.add_argument(
        "--variant", default="standard", help="standard, mass_0.2, mass_1.5 or inverted_action"
    )
    ex.add_argument("--seed", type=int, default=0, help="seed of initial states and actions")
    ex.add_argument(
        "--task", default="pendulum", help="sim_bridge task: pendulum, cartpole or reacher"
    )
    ex.add_argument("--namespace", default="", help="namespace of the graph")
    ex.add_argument(
        "--domain-id",
        type=int,
        default=None,
        help="ROS_DOMAIN_ID of the exploration graph (default: a private one, 100 + pid %% 100, "
        "so it never meets a running control graph)",
    )
    ex.add_argument(
        "--goal-images",
        type=int,
        default=0,
        metavar="N",
        help="SOLAR goal images: a scripted labeller labels solved frames, and after the "
        "random episodes further ones start near the solved state until N frames are "
        "labelled solved",
    )
    ex.add_argument(
        "--goal-episodes",
        type=int,
        default=0,
        metavar="N",
        help="after the random episodes, N more start near the task's solved state (its goal "
        "distribution) under the same random actions: evidence where control needs it (any "
        "task, no labels)",
    )
    ex.add_argument("--json", default=None, help="write the run summary to this JSON file")
    ex.add_argument("--info", action="store_true", help="print `bag info` of the result")
    ex.add_argument("--verbose", action="store_true", help="show the nodes' output")
    ex.set_defaults(func=_cmd_explore)

    tr = sub.add_parser(
        "train",
        help="train the DLGPD model from recorded bags",
        description="Jointly train encoder, decoder, transition and reward GPs "
        "on the complete episodes of the bags (exploration, control or labelled runs); "
        "writes checkpoint, JSON record and plots to --out.",
    )
    tr.add_argument("--bags", nargs="+", required=True, help="bag directories")
    tr.add_argument("--out", required=True, help="output model folder, e.g. models/NAME")
    tr.add_argument(
        "--task",
        default="pendulum",
        help="the bags' sim_bridge task (pendulum, cartpole, reacher); other tasks' bags are "
        "refused",
    )
    tr.add_argument(
        "--config",
        default="fast",
        choices=["fast", "stacked", "paper", "d2e"],
        help="recipe: fast (32x32, light CNN, the position-and-difference latent: each frame's "
        "code and its change; 140 epochs), stacked (the same CNN on both frames at once, 250 "
        "epochs: the models before it) or paper (64x64, 2000 epochs) DLGPD models, or d2e "
        "(Dream to Explore's iGMM-VAE and recurrent GP; not yet usable for control)",
    )
    tr.add_argument(
        "--updates",
        type=int,
        default=None,
        metavar="N",
        help="d2e: world-model updates (each on 50 chunks of 10 steps; default 1000)",
    )
    tr.add_argument(
        "--network",
        choices=["paper", "fast"],
        default=None,
        help="d2e: D2E's 64x64 network (default) or DLGPD's 32x32 fast CNN (about 5x less time "
        "per update), both with latent size 10 unless --latent-dim",
    )
    tr.add_argument(
        "--prior",
        choices=["igmm", "gaussian"],
        default=None,
        help="d2e: the VAE's prior, the infinite Gaussian mixture (default) or N(0, I) (the "
        "ablation)",
    )
    tr.add_argument(
        "--inducing",
        type=int,
        default=None,
        metavar="M",
        help="d2e: inducing points of each of the recurrent GP's sparse variational GPs "
        "(default 64)",
    )
    tr.add_argument(
        "--lag",
        type=int,
        default=None,
        metavar="L",
        help="d2e: the recurrent GP's lag on states and actions (default 2, the paper's)",
    )
    tr.add_argument("--epochs", type=int, default=None, help="override the recipe's epochs")
    tr.add_argument("--batch", type=int, default=None, help="transitions per batch")
    tr.add_argument(
        "--threads",
        type=int,
        default=None,
        metavar="N",
        help="torch threads for training (default: the recipe's 2; 1 lets two runs share two "
        "cores)",
    )
    tr.add_argument(
        "--lr", type=float, default=None, help="Adam learning rate (also for --config d2e)"
    )
    tr.add_argument(
        "--final-lr",
        type=float,
        default=None,
        help="decay the learning rate along a half cosine to this at the last epoch "
        "(default: the recipe's)",
    )
    tr.add_argument(
        "--retries",
        type=int,
        default=0,
        metavar="N",
        help="when the verdict says NOT FIT, train again with seed + 1000, + 2000, ..., up to "
        "N more times (attempts in OUT/attempts/; the fit one, or else the best, is kept in OUT)",
    )
    tr.add_argument(
        "--plateau-check",
        type=int,
        default=None,
        metavar="E",
        help="after epoch E, stop the run (judged NOT FIT, so --retries moves on) when its "
        "reconstruction term fell by less than --plateau-drop since epoch E/2: stuck on a "
        "plateau (default: the recipe's, off)",
    )
    tr.add_argument(
        "--plateau-drop",
        type=float,
        default=None,
        metavar="F",
        help="the fall --plateau-check needs, a fraction (default: the recipe's, 0.1)",
    )
    tr.add_argument(
        "--latent-dim",
        type=int,
        default=None,
        metavar="D",
        help="latent size (default: the network's, 3); the planner and GPs follow the model",
    )
    tr.add_argument(
        "--frame-code",
        type=int,
        default=None,
        metavar="M",
        help="encode each frame to a code of size M and use [code of the newer frame, its "
        "change] as the latent (size 2M; default: the recipe's, 0 = the stacked-frame encoder)",
    )
    tr.add_argument(
        "--transition-warmup",
        type=int,
        default=None,
        metavar="EPOCHS",
        help="raise the transition-GP weight linearly to its full value over the first EPOCHS "
        "epochs (default: the recipe's)",
    )
    tr.add_argument(
        "--transition-weight",
        type=float,
        default=None,
        metavar="W",
        help="weight of the transition-GP marginal likelihood (default: the recipe's, 20 for "
        "fast, 1 for paper; with --config d2e the RGP's transition ELBO, default 1)",
    )
    tr.add_argument(
        "--final-transition-weight",
        type=float,
        default=None,
        metavar="W",
        help="decay the transition-GP weight along a half cosine to this at the last epoch "
        "(default: constant)",
    )
    tr.add_argument(
        "--sample-noise",
        type=float,
        default=None,
        metavar="F",
        help="the latent sample's std is at least F x the batch's spread of encoder means "
        "(default: the recipe's; 0 = the encoder's sigma alone)",
    )
    tr.add_argument(
        "--motion-weight",
        type=float,
        default=None,
        metavar="W",
        help="weight each pixel's reconstruction by 1 + W x its change between the two frames, "
        "so the latent must carry the velocity (default: the recipe's; 0 = plain BCE; also "
        "--config d2e)",
    )
    tr.add_argument(
        "--initial-std",
        type=float,
        default=None,
        metavar="S",
        help="the encoder's sigma at initialisation, the same for every input (default: the "
        "paper's, about 1; every trained encoder ends at its 0.01 floor; also --config d2e)",
    )
    tr.add_argument(
        "--multistep-weight",
        type=float,
        default=None,
        metavar="W",
        help="weight of the open-loop term: the transition GP conditioned on half of each "
        "batch's episodes predicts the other half --multistep-horizon steps ahead (--config "
        "d2e: the RGP mean rolled that far from every chunk step) (default: the recipe's; "
        "d2e: 0; 0 = the paper's one-step objective alone)",
    )
    tr.add_argument(
        "--predict-weight",
        type=float,
        default=None,
        metavar="W",
        help="weight of decoding the open-loop term's predictions and scoring them against the "
        "observations they predict, so the latent must carry what the future frames need (a "
        "velocity) (default: the recipe's, 0 = off; uses --multistep-horizon)",
    )
    tr.add_argument(
        "--multistep-horizon",
        type=int,
        default=None,
        metavar="H",
        help="steps ahead of the open-loop term (default: the recipe's; d2e: 5, at most its "
        "chunk of 10)",
    )
    tr.add_argument(
        "--candidates",
        type=int,
        default=None,
        help="train N initialisations (seeds S, S+1000, ...) for --candidate-epochs each and "
        "continue the best by --candidate-score (default: the recipe's)",
    )
    tr.add_argument("--candidate-epochs", type=int, default=None, help="epochs of each candidate")
    tr.add_argument(
        "--candidate-score",
        default=None,
        metavar="{verdict,loss}",
        help="how the candidates are ranked: the held-out open-loop verdict margin, or the "
        "training loss of their last epoch (default: the recipe's)",
    )
    tr.add_argument(
        "--select-every",
        type=int,
        default=None,
        help="validate every N epochs (open-loop latent RMSE, held-out episodes) and keep "
        "the best checkpoint; 0 keeps the last epoch (default: the recipe's)",
    )
    tr.add_argument("--seed", type=int, default=0, help="seed of initialisation and shuffling")
    tr.add_argument("--max-rollouts", type=int, default=0, help="use at most N rollouts (0 = all)")
    tr.add_argument(
        "--window",
        type=int,
        default=28,
        help="transitions per training rollout: longer episodes (control runs) are cut into "
        "non-overlapping windows of this many, the remainder dropped (default 28 = the "
        "exploration episodes)",
    )
    tr.add_argument(
        "--init", default=None, help="fine-tune: start from this model folder's weights"
    )
    tr.add_argument(
        "--resume",
        action="store_true",
        help="continue a killed run with the same command from its last per-epoch state "
        "(--out/train_state.pt)",
    )
    tr.add_argument("--force", action="store_true", help="overwrite an existing --out folder")
    tr.set_defaults(func=_cmd_train)

    ev = sub.add_parser(
        "evaluate",
        help="closed-loop swing-up trials without ROS",
        description="Swing-up trials in the ROS-free env from pixels, planning "
        "with CEM on the model conditioned on evidence rollouts.",
    )
    _model_and_evidence_args(ev)
    ev.add_argument("--variant", default="standard", help="variant of the simulated pendulum")
    ev.add_argument("--episodes", type=int, default=3, help="number of trials")
    ev.add_argument("--seed", type=int, default=0, help="start-state seed of the first trial")
    ev.add_argument(
        "--cem",
        default="paper",
        choices=["paper", "fast"],
        help="paper: 1000 x 30 iterations, horizon 20; fast: the live planner's CEM (planner "
        f"defaults: {LIVE.cem_size()}, warm start, kept elites, smooth noise)",
    )
    _planner_override_args(ev)
    ev.add_argument(
        "--reward-samples",
        type=int,
        default=0,
        help="average the reward GP over this many samples of the predicted state",
    )
    ev.add_argument(
        "--posterior",
        default="exact",
        choices=["exact", "sparse"],
        help="exact GP means, or the projected-process means the live planner uses",
    )
    ev.add_argument(
        "--inducing-points",
        type=int,
        default=None,
        help="at most N inducing points per GP for --posterior sparse (gp_dynamics default)",
    )
    ev.add_argument("--steps", type=int, default=150, help="planned steps per trial")
    ev.add_argument(
        "--method",
        default=None,
        choices=["cem", "ilqr", "cem_ilqr", "policy"],
        help="planning method (cem_ilqr: CEM proposes, iLQR refines; policy: the actor of "
        "--policy; default: the planner's)",
    )
    ev.add_argument(
        "--policy",
        default=None,
        help="method policy: the policy file (dlgpd train-policy); on a d2e model cem, ilqr "
        "and cem_ilqr take its critic as the plans' terminal value",
    )
    ev.add_argument(
        "--ilqr-iterations",
        type=int,
        default=None,
        help="iLQR iterations per step (default: the planner's)",
    )
    ev.add_argument(
        "--terminal-weight",
        type=float,
        default=None,
        help="weight of the final state's reward in each plan's return (default: the planner's)",
    )
    ev.add_argument(
        "--budget-quantile",
        type=float,
        default=None,
        help="> 0: --plan-budget bounds whole plans, as the planner's budget_quantile "
        "(default: the planner's; methods other than cem)",
    )
    ev.add_argument(
        "--rollout-workers",
        type=int,
        default=None,
        help="worker processes scoring a share of CEM's candidates on the other cores, as the "
        "planner's rollout_workers (default: the planner's)",
    )
    ev.add_argument(
        "--value-gamma",
        type=float,
        default=None,
        help="fit a terminal value by value iteration on the evidence's snapshot with this "
        "discount and add it at each plan's final state (0: none; default: gp_dynamics')",
    )
    ev.add_argument(
        "--plan-budget",
        type=float,
        default=None,
        help="seconds per plan, cut as the live planner cuts it (0: none; default: the live "
        "planner's with --cem fast, none with --cem paper)",
    )
    ev.add_argument(
        "--refit-steps",
        type=int,
        default=0,
        metavar="N",
        help="before planning, N Adam steps on the GPs' hyperparameters (exact marginal "
        "likelihood of the evidence, from the trained values; about 1.2 s per step at 50 "
        "rollouts on one thread); 0: the trained hyperparameters",
    )
    ev.add_argument(
        "--refit-points",
        type=int,
        default=None,
        metavar="M",
        help="fit the refit's likelihood on M evidence transitions drawn at random (seed 0; "
        "the cost falls as M^3); 0: all (default: gp_dynamics' refit_points)",
    )
    ev.add_argument("--json", default=None, help="write the per-episode record here")
    ev.add_argument(
        "--success-model",
        default=None,
        help="plan on this success.json (reward: labels, SOLAR) instead of the reward GP; the "
        "returns reported are still the simulator's dense reward",
    )
    ev.add_argument(
        "--neural",
        default=None,
        help="plan on this neural baseline (train-neural) fine-tuned on the evidence rollouts "
        "instead of the GPs conditioned on them (CEM only)",
    )
    ev.add_argument(
        "--finetune-steps",
        type=int,
        default=None,
        help="Adam steps of --neural fine-tuning on the evidence (default: NeuralConfig's)",
    )
    ev.set_defaults(func=_cmd_evaluate)
    jd = sub.add_parser(
        "judge",
        help="the fitness verdict of a model on any recording (data only, no simulator)",
        description="Conditions the GPs on the first --evidence-rollouts rollouts of the bags "
        "and predicts the next --episodes open loop; prints the verdict (exit status 0 fit, 1 "
        "not fit) and with --write appends it to the model's model.json, where it becomes the "
        "model's verdict (the weights are untouched).",
    )
    jd.add_argument("--model", required=True, help="model folder")
    jd.add_argument("--bags", nargs="+", help="recorded bags (best: unseen)")
    jd.add_argument(
        "--verdict-set",
        action="store_true",
        help="judge on the verdict set of the model's own training instead of --bags (rebuilt "
        "from its record: the same bags, seed and settings; the rule may have changed since)",
    )
    jd.add_argument(
        "--episodes", type=int, default=150, help="episodes to predict (more: less noise)"
    )
    jd.add_argument("--evidence-rollouts", type=int, default=50, help="GP evidence rollouts")
    jd.add_argument("--threads", type=int, default=2, help="torch threads")
    jd.add_argument("--write", action="store_true", help="append the judgement to model.json")
    jd.set_defaults(func=_cmd_judge)

    rp = sub.add_parser(
        "report",
        help="regenerate DLGPD's experiments (cached grid, figures, HTML and Markdown)",
        description="Runs the evidence-swap grid with the model (matching vs standard evidence "
        "per variant and evidence size, the neural baseline, the perfect-model and hanging "
        "yardsticks), caching every cell, and writes OUT/index.html, report.md, report.json "
        "and the figures. Missing evidence pools are recorded first.",
    )
    rp.add_argument("--model", default="models/pendulum", help="model folder")
    rp.add_argument("--out", default="reports/latest", help="report folder")
    rp.add_argument(
        "--scale",
        default="full",
        choices=["full", "quick", "test"],
        help="full: the whole grid (<= 90 min); quick: a few cells (<= 10 min)",
    )
    rp.add_argument(
        "--quick", dest="scale", action="store_const", const="quick", help="same as --scale quick"
    )
    rp.add_argument("--cache", default="reports/cache", help="cell cache folder")
    rp.add_argument("--bag-root", default="bags", help="where the evidence pools live")
    rp.add_argument("--jobs", type=int, default=2, help="cells computed at once (1 thread each)")
    rp.set_defaults(func=_cmd_report)

    ys = sub.add_parser(
        "yardstick",
        help="swing-up trials planned on the true dynamics (perfect-model CEM)",
        description="The yardstick of every learned-model result: the same CEM, start states "
        "and score as `dlgpd evaluate`, planning on the simulator's own equations.",
    )
    ys.add_argument("--task", default="pendulum", help="pendulum, cartpole or reacher")
    ys.add_argument("--variant", nargs="+", default=["standard"], help="the task's variants")
    ys.add_argument("--episodes", type=int, default=9, help="trials per variant")
    ys.add_argument("--seed", type=int, default=0, help="start-state seed of the first trial")
    ys.add_argument(
        "--cem",
        default="fast",
        choices=["paper", "fast"],
        help=f"fast: the live planner's CEM ({LIVE.cem_size()}; no time budget: the perfect "
        "model is cheap); paper: 1000 x 30, horizon 20",
    )
    ys.add_argument("--horizon", type=int, default=None, help="override the planning horizon")
    ys.add_argument("--steps", type=int, default=150, help="planned steps per trial")
    ys.add_argument(
        "--still", action="store_true", help="zero action instead of planning (hanging still)"
    )
    ys.add_argument(
        "--terminal-weight",
        type=float,
        default=None,
        help="weight of the final state's true reward in each plan's return (default: the "
        "planner's)",
    )
    ys.add_argument(
        "--coast-steps",
        type=int,
        default=None,
        help="steps at zero action simulated after each plan's horizon, true rewards added "
        "(default: the planner's)",
    )
    ys.add_argument(
        "--value",
        default="none",
        choices=["none", "exact"],
        help="exact: add the pendulum's true optimal value (value iteration on its closed form, "
        "the discount of gp_dynamics' value_gamma) at each plan's final state, as the live "
        "planner adds the value it fits on the evidence: the same objective without model error",
    )
    ys.add_argument("--json", default=None, help="write the per-variant record here")
    ys.set_defaults(func=_cmd_yardstick)
    _add_control_parsers(sub)

    tn = sub.add_parser(
        "train-neural",
        help="train the neural-dynamics baseline (latent MLP ensemble) on a model's encoder",
        description="An ensemble of latent MLPs (transition and reward) on the frozen encoder's "
        "means of the bags: the baseline `evaluate --neural` fine-tunes on the evidence "
        "rollouts and plans on with the same CEM as the GP model.",
    )
    tn.add_argument("--model", required=True, help="model folder (its encoder is used frozen)")
    tn.add_argument("--bags", nargs="+", required=True, help="training bags (standard data)")
    tn.add_argument("--out", required=True, help="weights file to write (.pt; record beside)")
    tn.add_argument("--max-rollouts", type=int, default=0, help="rollouts to use (0 = all)")
    tn.add_argument("--epochs", type=int, default=None, help="passes over the data")
    tn.add_argument("--members", type=int, default=None, help="ensemble members")
    tn.add_argument("--seed", type=int, default=None, help="initialisation and shuffle seed")
    tn.set_defaults(func=_cmd_train_neural)

    tp = sub.add_parser(
        "train-policy",
        help="learn a latent actor-critic in imagination on a model's GPs (method policy)",
        description="Conditions the model's GPs on evidence rollouts (as evaluate does), then "
        "trains an actor (latent -> action) and a critic on imagined rollouts from the "
        "evidence's encoded states (Dream to Explore's actor-critic in imagination, on the "
        "DLGPD GP means). Writes OUT.safetensors, OUT.json (provenance, learning curve) and "
        "OUT.png. The policy acts for this model and was learned on this evidence: after an "
        "evidence swap it does not adapt until learned again.",
    )
    _model_and_evidence_args(tp)
    tp.add_argument(
        "--posterior", default="sparse", choices=["exact", "sparse"], help="GP means to learn on"
    )
    tp.add_argument(
        "--inducing-points",
        type=int,
        default=None,
        help="for --posterior sparse (default: gp_dynamics')",
    )
    tp.add_argument(
        "--success-model",
        default=None,
        help="learn on this success.json's log-probability of success (reward: labels) "
        "instead of the reward GP",
    )
    tp.add_argument("--out", default=None, help="policy file (default: MODEL/policy)")
    tp.add_argument("--updates", type=int, default=None, help="actor-critic updates")
    tp.add_argument("--horizon", type=int, default=None, help="imagined steps per rollout")
    tp.add_argument("--gamma", type=float, default=None, help="discount")
    tp.add_argument("--temperature", type=float, default=None, help="entropy weight")
    tp.add_argument("--seed", type=int, default=None, help="initialisation and sampling seed")
    tp.add_argument(
        "--init-policy",
        default=None,
        help="continue this policy's actor and critic (learned on --model) instead of new ones",
    )
    tp.add_argument(
        "--seeds",
        type=int,
        default=1,
        help="learn this many policies, seeds SEED .. SEED+C-1, and keep the best by "
        "--select-trials (default 1)",
    )
    tp.add_argument(
        "--select-trials",
        type=int,
        default=0,
        help="judge each policy by this many real trials of the model's task (ROS-free env, "
        "deterministic actor) and keep the best mean return; they are real-environment steps, "
        "counted in the policy's record (default 0: no trials)",
    )
    tp.add_argument(
        "--select-seed",
        type=int,
        default=None,
        help="first start seed of the selection trials (default 5000: none of the evaluations')",
    )
    tp.add_argument(
        "--variant",
        default=None,
        help="the world the selection trials run in (default: the evidence's one variant)",
    )
    tp.set_defaults(func=_cmd_train_policy)

    dl = sub.add_parser(
        "d2e",
        help="Dream to Explore's loop offline: world model, one real episode, actor-critic",
        description="Algorithm 1 of Dream to Explore in the ROS-free env: each iteration "
        "updates the D2E world model (--init, from `dlgpd train --config d2e`) on the replay, "
        "learns the actor-critic in imagination on its recurrent GP, collects one episode with "
        "the actor and evaluates the deterministic actor from the swing-up start. Writes "
        "OUT/curve.json and OUT/curve.png (real steps vs return) after every iteration, "
        "OUT/model and OUT/policy at the end.",
    )
    dl.add_argument("--init", required=True, help="the D2E model folder to start from")
    dl.add_argument(
        "--bags", nargs="+", required=True, help="initial replay (e.g. exploration bags)"
    )
    dl.add_argument("--out", required=True, help="output folder")
    dl.add_argument(
        "--init-policy",
        default=None,
        help="continue this policy's actor and critic (from `dlgpd train-policy` on --init); "
        "default: a new actor",
    )
    dl.add_argument("--iterations", type=int, default=10, help="loop iterations (K)")
    dl.add_argument(
        "--model-updates", type=int, default=100, help="world-model updates per iteration"
    )
    dl.add_argument(
        "--policy-updates", type=int, default=300, help="actor-critic updates per iteration"
    )
    dl.add_argument("--steps", type=int, default=150, help="steps of each real episode")
    dl.add_argument(
        "--collected-share",
        type=float,
        default=0.0,
        help="share of the world model's chunks and the actor's start states drawn from the "
        "loop's own episodes (default 0: uniform over the replay, the paper's)",
    )
    dl.add_argument(
        "--select-trials",
        type=int,
        default=0,
        help="after each iteration, this many more deterministic trials (real steps) from "
        "starts of their own; keep the iteration (world model and policy) with the best mean "
        "return, with --init-policy the given actor on --init as iteration 0 too (default 0: "
        "keep the last iteration's)",
    )
    dl.add_argument(
        "--select-seed",
        type=int,
        default=None,
        help="start-state seed of the first selection trial, the next add 1 each (default: "
        "dlgpd_bringup.d2e_loop.LoopConfig.select_seed)",
    )
    dl.add_argument("--seed", type=int, default=0, help="update, start-state and action seed")
    dl.add_argument(
        "--eval-seed", type=int, default=0, help="start-state seed of the evaluation trials"
    )
    dl.add_argument("--force", action="store_true", help="overwrite an existing --out folder")
    dl.set_defaults(func=_cmd_d2e)

    rw = sub.add_parser(
        "train-reward",
        help="fit SOLAR's success model to labelled bags (adds success.json to the model)",
        description="Logistic regression with a quadratic cost on the frozen encoder's latents "
        "and the actions, fitted to the bags' labeler/sparse_reward labels (1 solved, 0 "
        "failed); writes MODEL/success.json with its provenance and a held-out check.",
    )
    rw.add_argument("--model", required=True, help="model folder (its encoder is used frozen)")
    rw.add_argument("--bags", nargs="+", required=True, help="labelled bags")
    rw.add_argument("--l2", type=float, default=1e-2, help="L2 penalty per label")
    rw.add_argument(
        "--curvature",
        type=float,
        default=None,
        help="penalty factor of the quadratic terms (1 = SOLAR's plain quadratic; larger keeps "
        "the cost closer to a ramp towards the solved states, so hanging is not a local "
        "optimum; default: gp_dynamics.success.CURVATURE)",
    )
    rw.add_argument("--seed", type=int, default=0, help="seed of the held-out split")
    rw.add_argument(
        "--unlabelled",
        choices=["ignore", "failed"],
        default="ignore",
        help="frames without a label: ignore them (episode-mode labels), or count them as "
        "failed (frame-mode labels, e.g. explore --goal-images: solved frames are labelled)",
    )
    rw.add_argument(
        "--out", default=None, help="success file to write (default: MODEL/success.json)"
    )
    rw.set_defaults(func=_cmd_train_reward)

    im = sub.add_parser(
        "improve",
        help="SOLAR's loop (offline, or --live through the graph): control on the success "
        "model, label, refit, repeat",
        description="Each iteration runs --episodes swing-ups planning on the success model "
        "(reward: labels; no dense reward is used) - in the ROS-free env, or with --live through "
        "the live graph (one `dlgpd control` run per iteration, its labels recorded) - has a "
        "labeller label them (the scripted one with its delay, flips and mode, or with --live a "
        "person), refits the success model on all labels and (offline, --grow-evidence) appends "
        "the episodes to the GP evidence. Writes OUT/success.json, OUT/improve.json and the "
        "learning curve OUT/improve.png; the true returns there are the simulator's, for "
        "evaluation only.",
    )
    im.add_argument("--model", required=True, help="model folder (its encoder is used frozen)")
    im.add_argument(
        "--live",
        action="store_true",
        help="run the loop through the live graph: each iteration a `dlgpd control` run with a "
        "labeller (scripted node, or a person: --labeller keyboard and `dlgpd label` in "
        "another terminal), its own bag OUT/iterK/bag, the success model refitted on the "
        "recorded labels",
    )
    im.add_argument("--realtime", action="store_true", help="--live: 20 Hz wall clock")
    im.add_argument("--bag-root", default="bags", help="--live: gp_dynamics' bag root")
    im.add_argument(
        "--labels", nargs="+", required=True, help="labelled bags to start from (goal images)"
    )
    im.add_argument(
        "--unlabelled",
        choices=["ignore", "failed"],
        default="failed",
        help="unlabelled frames of --labels (as in train-reward; default failed: goal-image "
        "bags label only the solved frames)",
    )
    im.add_argument("--evidence", nargs="+", required=True, help="GP evidence bags")
    im.add_argument("--max-rollouts", type=int, default=50, help="evidence rollouts (0 = all)")
    im.add_argument("--evidence-seed", type=int, default=0, help="evidence draw (-1: first N)")
    im.add_argument("--out", required=True, help="output folder")
    im.add_argument("--iterations", type=int, default=5)
    im.add_argument("--episodes", type=int, default=10, help="controlled episodes per iteration")
    im.add_argument(
        "--labeller",
        default="scripted",
        choices=["scripted", "keyboard"],
        help="who labels: scripted (stands in for a person), or keyboard (--live only: a person "
        "runs `dlgpd label` in another terminal)",
    )
    _label_args(im, "--")
    im.add_argument("--seed", type=int, default=0, help="start seed of the first episode")
    im.add_argument("--steps", type=int, default=150, help="planned steps per episode")
    im.add_argument(
        "--grow-evidence",
        action="store_true",
        help="append every episode's transitions to the GP evidence (default: keep it fixed; "
        "growing it made the loop worse, see README)",
    )
    im.add_argument(
        "--max-evidence-transitions",
        type=int,
        default=None,
        help="the grown evidence keeps at most this many transitions, the oldest leave first "
        "(0 = no limit; default: gp_dynamics')",
    )
    im.add_argument("--curvature", type=float, default=None, help="as in train-reward")
    im.add_argument("--cem", default="fast", choices=["paper", "fast"])
    im.add_argument("--candidates", type=int, default=None)
    im.add_argument("--iterations-cem", dest="iterations_cem", type=int, default=None)
    im.add_argument("--horizon", type=int, default=None)
    im.add_argument("--posterior", default="sparse", choices=["exact", "sparse"])
    im.add_argument("--inducing-points", type=int, default=384)
    im.add_argument("--method", default="cem_ilqr", choices=["cem", "ilqr", "cem_ilqr"])
    im.add_argument("--ilqr-iterations", type=int, default=None)
    im.add_argument(
        "--value-gamma",
        type=float,
        default=None,
        help="terminal value discount, fitted on every iteration's success model as gp_dynamics "
        "fits it (0: none; default: gp_dynamics')",
    )
    im.add_argument(
        "--plan-budget",
        type=float,
        default=0.0,
        help="seconds per plan, cut as the live planner cuts it (0: full iterations)",
    )
    _graph_client_args(im)
    im.set_defaults(func=_cmd_improve)

    lab = sub.add_parser(
        "label",
        help="label a running graph's episodes from this terminal (SOLAR sparse labels)",
        description="The keyboard labeller in this terminal: s or space = solved, f = failed, "
        "u = undo, q = quit. Publishes labeler/sparse_reward (dlgpd_interfaces/SparseLabel) "
        "for the graph on ROS_DOMAIN_ID (default 42, as `dlgpd up` and `dlgpd control`).",
    )
    lab.add_argument(
        "--mode",
        choices=["episode", "frame"],
        default="episode",
        help="episode: the last --last-n frames of each episode get 1 if solved was pressed "
        "during it, else 0 (SOLAR); frame: frames within --window s after a press",
    )
    lab.add_argument("--last-n", type=int, default=5, help="episode mode: frames labelled")
    lab.add_argument("--window", type=float, default=0.5, help="frame mode: seconds per press")
    lab.add_argument("--namespace", default="", help="the graph's namespace")
    lab.add_argument("--domain-id", type=int, default=None, help="ROS domain (default 42)")
    lab.set_defaults(func=_cmd_label)

    bag = sub.add_parser(
        "bag", help="inspect and repair bags", description="Inspect and repair rosbag2 MCAP bags."
    )
    bag_sub = bag.add_subparsers(dest="bag_command", required=True, metavar="BAGCOMMAND")
    info = bag_sub.add_parser(
        "info",
        help="topics, types, counts, duration, episodes",
        description="Summarise a bag from its data (also a damaged one).",
    )
    info.add_argument("bag", help="bag directory")
    info.add_argument("--yaml", action="store_true", help="machine-readable output")
    info.set_defaults(func=_cmd_bag_info)
    rec = bag_sub.add_parser(
        "recover",
        help="repair a bag whose recorder was killed",
        description="Rewrite files without footer from their complete "
        "chunks (originals kept as *.mcap.damaged) and rebuild "
        "metadata.yaml.",
    )
    rec.add_argument("bag", help="bag directory")
    rec.set_defaults(func=_cmd_bag_recover)
    pl = bag_sub.add_parser(
        "play",
        help="publish a bag's messages into a running graph",
        description="Publish the bag's messages (raw CDR, not re-serialised) with their "
        "recorded QoS and timing. Split and recovered bags play whole; a damaged file plays "
        "up to its damage. Ctrl-C stops. Uses ROS_DOMAIN_ID (default 42, as `dlgpd up`).",
    )
    pl.add_argument("bag", help="bag directory")
    pl.add_argument("--rate", type=float, default=1.0, help="speed factor (2 = twice as fast)")
    pl.add_argument("--loop", action="store_true", help="start again at the end, until Ctrl-C")
    pl.add_argument("--topics", nargs="+", default=None, help="play only these topics")
    pl.add_argument(
        "--remap", nargs="+", default=None, metavar="OLD:=NEW", help="publish OLD as NEW"
    )
    pl.add_argument(
        "--start-offset", type=float, default=0.0, help="skip this many seconds of the bag"
    )
    pl.add_argument(
        "--clock",
        type=float,
        nargs="?",
        const=40.0,
        default=None,
        metavar="HZ",
        help="publish /clock from the bag's time (default 40 Hz) for use_sim_time nodes",
    )
    pl.add_argument(
        "--delay", type=float, default=2.0, help="seconds for discovery before the first message"
    )
    pl.add_argument(
        "--wait-for-subscribers",
        type=int,
        default=0,
        metavar="N",
        help="first wait (up to 60 s) until every played topic has N subscribers",
    )
    pl.add_argument("--domain-id", type=int, default=None, help="ROS domain (default 42)")
    pl.set_defaults(func=_cmd_bag_play)
    df = bag_sub.add_parser(
        "diff",
        help="compare one topic of two bags, matched by header stamp",
        description="Match the topic's messages of bags A and B by header stamp and report "
        "the largest absolute difference of each numeric field and how many other fields "
        "differ; exit 0 when every message matches within --tolerance.",
    )
    df.add_argument("a", help="bag directory A")
    df.add_argument("b", help="bag directory B")
    df.add_argument("--topic", required=True, help="topic, e.g. latent")
    df.add_argument(
        "--tolerance", type=float, default=0.0, help="allowed |A - B| of numeric fields"
    )
    df.add_argument(
        "--ignore", nargs="+", default=(), help="fields left out of the verdict, e.g. model_id"
    )
    df.set_defaults(func=_cmd_bag_diff)
    return parser


def _raise_interrupt(signum, _frame) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    args = build_parser().parse_args(argv)
    if args.command != "up":  # `up` installs its own handlers; elsewhere SIGTERM = Ctrl-C
        signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except (ValueError, FileNotFoundError, FileExistsError, TimeoutError, RuntimeError) as exc:
        print(f"dlgpd {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
