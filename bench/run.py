"""Benchmarks (`make bench`): numbers go to bench/results/bench.json and are printed.

- explore: `dlgpd explore` throughput in transitions per second (lockstep, separate processes).
- render: MuJoCo EGL rendering time per 64x64 frame (the pendulum's; per task under "tasks",
  the cart-pole's and the reacher's supersampled).
- recorder: highest paced message rate the recorder node sustains with zero drops.
- train: wall time of the default training recipe from bags, validation, a 3-trial evaluation.
- control: `dlgpd control --realtime` frame-in -> command-out latency p50/p95, deadline misses
  per episode and returns for 25..200 evidence rollouts; evidence swap time through the
  service for 50 and 200 rollouts, plain and with a 30-step hyperparameter refit; ROS-free plan
  time of the sparse and exact posteriors.

- methods: ROS-free ms per plan of cem, ilqr and cem_ilqr (live settings, 50 rollouts).
- workers: ROS-free ms per scoring of N candidates x horizon H, alone and with one rollout
  worker process (planner.workers) scoring half.
- live_methods: each planning method in the live graph at 20 Hz (latency, misses, frame ages),
  planning ahead (the default), and cem_ilqr and ilqr without (--no-plan-ahead) as the yardstick;
  then each method on the shipped D2E model (its policy; the planners on its recurrent GP).
- play: `dlgpd bag play` arrival-time error p95 at rate 1 and the highest sustained image rate.

- recipe_study (opt-in, hours): issue 15's training study, tools/recipe_study.sh over the fresh
  training bags x STUDY_SEEDS (default 0-4) with the candidate recipe.
- recipe_confirm (opt-in, hours): its confirmation, the default recipe on train_s94/s95.
- recipe_aliasing (opt-in, hours): the reward-aliasing verdict's test, the default recipe on
  train_s97/s98 (recorded after the rule was set).

Usage: python bench/run.py [explore] [render] [recorder] [train] [control] [methods] [workers]
[live_methods] [play] [recipe_study] [recipe_confirm] [recipe_aliasing] (default: all but the
studies)
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results" / "bench.json"
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


def bench_explore(episodes: int = 100, repeats: int = 2) -> dict:
    runs = []
    for i in range(repeats):
        tmp = Path(tempfile.mkdtemp(prefix="dlgpd-bench-"))
        summary = tmp / "summary.json"
        started = time.monotonic()
        subprocess.run(
            [
                str(REPO / "dlgpd"),
                "explore",
                "--episodes",
                str(episodes),
                "--bag",
                str(tmp / "bag"),
                "--seed",
                str(i),
                "--json",
                str(summary),
            ],
            check=True,
            capture_output=True,
            text=True,
            env=os.environ | {"ROS_DOMAIN_ID": str(230 - i)},
        )
        wall = time.monotonic() - started
        result = json.loads(summary.read_text())
        size = sum(f.stat().st_size for f in (tmp / "bag").glob("*.mcap"))
        runs.append(
            {
                "transitions_per_s": result["transitions_per_s"],
                "transitions": result["transitions"],
                "stepping_s": result["seconds"],
                "wall_s_including_startup": wall,
                "command_timeouts": result["command_timeouts"],
                "bag_mb": size / 2**20,
            }
        )
        shutil.rmtree(tmp)
    best = max(r["transitions_per_s"] for r in runs)
    return {
        "episodes": episodes,
        "runs": runs,
        "transitions_per_s_best": best,
        "transitions_per_s_mean": float(np.mean([r["transitions_per_s"] for r in runs])),
        "target_transitions_per_s": 200,
    }


def bench_render(frames: int = 2000) -> dict:
    """ms per 64 px frame: the pendulum's direct render (top level, as before), and each task's
    own (``tasks``: the cart-pole and the reacher render at Task.supersample x and average)."""
    from sim_bridge.env import PendulumEnv
    from sim_bridge.tasks import TASKS, TaskEnv

    def timed(env, place) -> dict:
        env.render()  # context creation
        times = []
        for _ in range(frames):
            place()
            t = time.perf_counter()
            env.render()
            times.append(time.perf_counter() - t)
        env.close()
        ms = np.array(times) * 1e3
        return {
            "frames": frames,
            "ms_p50": float(np.median(ms)),
            "ms_p95": float(np.percentile(ms, 95)),
            "ms_mean": float(ms.mean()),
        }

    rng = np.random.default_rng(0)
    env = PendulumEnv()
    env.reset("random")
    out = timed(env, lambda: env.set_state(rng.uniform(-np.pi, np.pi), 0.0))
    out["tasks"] = {}
    for name in TASKS:
        task_env = TaskEnv(name, image_size=64, seed=0)
        out["tasks"][name] = timed(task_env, lambda e=task_env: e.reset("random")) | {
            "supersample": task_env.task.supersample
        }
    return out


def _recorder_trial(rate: float, seconds: float, payload: str, domain: int) -> dict:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image
    from std_msgs.msg import Float64MultiArray

    from dlgpd_bringup.launcher import Launcher, parse_graph
    from recording.bag import read_messages

    tmp = Path(tempfile.mkdtemp(prefix="dlgpd-rec-"))
    topic, msgtype = (
        ("bench/payload", "sensor_msgs/msg/Image")
        if payload == "image"
        else ("bench/payload", "std_msgs/msg/Float64MultiArray")
    )
    graph = parse_graph(
        {
            "nodes": [
                {
                    "name": "recorder",
                    "package": "recording",
                    "executable": "recorder",
                    "parameters": {"bag": str(tmp / "bag"), "topics": [f"{topic}:{msgtype}"]},
                }
            ]
        }
    )
    env = os.environ | {"ROS_DOMAIN_ID": str(domain)}
    launcher = Launcher(graph, tmp / "logs", env=env, output=None)
    launcher.start()
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node("bench_publisher", context=context)
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    cls = Image if payload == "image" else Float64MultiArray
    pub = node.create_publisher(cls, topic, qos)
    if payload == "image":
        msg = Image(
            height=64,
            width=64,
            encoding="rgb8",
            step=192,
            data=np.random.default_rng(0).integers(0, 255, 64 * 64 * 3, np.uint8).tobytes(),
        )
    else:
        msg = Float64MultiArray(data=[1.0])
    counts = {}

    def on_diag(d):
        for s in d.status:
            if "recorder" in s.name:
                counts.update({kv.key: int(kv.value) for kv in s.values})

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    deadline = time.monotonic() + 30
    while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)
    n = int(rate * seconds)
    start = time.perf_counter()
    for i in range(n):
        target = start + i / rate
        while time.perf_counter() < target:
            pass
        pub.publish(msg)
    achieved = n / (time.perf_counter() - start)
    time.sleep(2.0)
    node.destroy_node()
    context.try_shutdown()
    launcher.stop()
    recorded = sum(1 for _ in read_messages(tmp / "bag"))
    shutil.rmtree(tmp)
    return {
        "rate": rate,
        "achieved_rate": achieved,
        "published": n,
        "recorded": recorded,
        "dropped": n - recorded,
    }


def bench_recorder() -> dict:
    out = {}
    for payload, rates in (
        ("small", (2000, 5000, 7500, 10000, 20000)),
        ("image", (500, 1000, 2000, 4000)),
    ):
        trials = []
        for i, rate in enumerate(rates):
            trial = _recorder_trial(
                rate, 4.0, payload, domain=200 + i + (10 if payload == "image" else 0)
            )
            trials.append(trial)
            print(f"  recorder {payload}: {trial}", flush=True)
            if trial["dropped"]:
                break
        ok = [t["achieved_rate"] for t in trials if t["dropped"] == 0]
        out[payload] = {"trials": trials, "max_zero_drop_msgs_per_s": max(ok) if ok else 0.0}
    return out


def bench_train() -> dict:
    """Wall time of the default recipe from bags to a model, plus a short evaluation: the
    shipped model's command again (its seed and threads), so the checkpoint can be compared."""
    subprocess.run(
        [str(REPO / "tools" / "make_bags.sh"), "pendulum_train", "pendulum_evidence"], check=True
    )
    shipped = json.loads((REPO / "models/pendulum/model.json").read_text())
    tmp = Path(tempfile.mkdtemp(prefix="dlgpd-train-"))
    started = time.monotonic()
    subprocess.run(
        [
            str(REPO / "dlgpd"),
            "train",
            "--bags",
            str(REPO / "bags/pendulum_train"),
            "--out",
            str(tmp / "model"),
            *("--seed", str(shipped["seed"])),
            *("--threads", str(shipped["train_config"]["threads"])),
        ],
        check=True,
    )
    seconds = time.monotonic() - started
    record = json.loads((tmp / "model" / "model.json").read_text())
    subprocess.run(
        [
            str(REPO / "dlgpd"),
            "evaluate",
            "--model",
            str(tmp / "model"),
            "--evidence",
            str(REPO / "bags/pendulum_evidence"),
            "--max-rollouts",
            "50",
            "--episodes",
            "3",
            "--cem",
            "fast",
            "--json",
            str(tmp / "eval.json"),
        ],
        check=True,
    )
    evaluation = json.loads((tmp / "eval.json").read_text())
    shutil.rmtree(tmp)
    return {
        "train_wall_s": seconds,
        "target_s": 1200,
        "checkpoint_id": record["checkpoint_id"],
        "same_checkpoint_as_shipped": record["checkpoint_id"] == shipped["checkpoint_id"],
        "recipe": record["train_config"],
        "validation": record["validation"],
        "eval_mean_return": evaluation["mean_return"],
        "eval_successes": evaluation["successes"],
        "eval_episodes": 3,
    }


# issue 15's study: fresh training bags x seeds with the candidate recipe (opt-in: hours)
# (the position-and-difference latent, docs/NOTEBOOK.md "Planning horizon"; evaluated at the live budget on
# a pool recorded for it)
STUDY_BAGS = "bags/train_s91 bags/train_s92"
STUDY_SEEDS = os.environ.get("STUDY_SEEDS", "0 1 2 3 4")
STUDY_RECIPE = [
    *("--epochs", "140", "--final-lr", "3e-4", "--select-every", "10"),
    *("--frame-code", "2", "--initial-std", "0.0101"),
]
STUDY_EVAL = {
    "EVIDENCE": "bags/study_evidence",
    "BUDGET": "0.035",
    "EVAL_ARGS": "--posterior sparse",
}
# the confirmation (README "Training"): the default recipe, frozen, on bags recorded for it
CONFIRM_BAGS = "bags/train_s94 bags/train_s95"
CONFIRM_EVAL = STUDY_EVAL | {"EVIDENCE": "bags/confirm_evidence"}
# the reward-aliasing verdict's test (README "Fitness verdict"): bags recorded after it was set
ALIASING_BAGS = "bags/train_s97 bags/train_s98"


def _study(name: str, bags: str, recipe: list[str], evaluation: dict) -> dict:
    """Train, judge and evaluate every (bag, seed) of a study (tools/recipe_study.sh: 3
    evidence draws x 3 start seeds each, the live planner at its 35 ms budget); finished runs in
    bench/results/NAME are reused, so a repeated call only does what is missing."""
    needed = [Path(b).name for b in bags.split()] + [Path(evaluation["EVIDENCE"]).name]
    subprocess.run([str(REPO / "tools" / "make_bags.sh"), *needed], check=True)
    out = RESULTS.parent / name
    subprocess.run(
        [str(REPO / "tools" / "recipe_study.sh"), str(out), bags, STUDY_SEEDS, *recipe],
        check=True,
        cwd=REPO,
        env=os.environ | evaluation,
    )
    summary = json.loads((out / "summary.json").read_text())
    return summary | {
        "recipe": recipe or "the default (--config fast)",
        "bags": bags,
        "seeds": STUDY_SEEDS,
        "evaluation": evaluation,
    }


def bench_recipe_study() -> dict:
    return _study("recipe_study", STUDY_BAGS, STUDY_RECIPE, STUDY_EVAL)


def bench_recipe_confirm() -> dict:
    return _study("recipe_confirm", CONFIRM_BAGS, [], CONFIRM_EVAL)


def bench_recipe_aliasing() -> dict:
    return _study("recipe_aliasing", ALIASING_BAGS, [], CONFIRM_EVAL)


def _plan_times(sizes: list[int]) -> dict:
    """ROS-free: ms per CEM plan (shipped settings) with sparse and exact GP means, 1 thread."""
    code = f"""
import json, time, torch
from gp_dynamics.data import load_rollouts, select_rollouts
from gp_dynamics.evidence import build_evidence
from gp_dynamics.model import load_model, mean_snapshots
from gp_dynamics.objective import make_mean_objective
from gp_dynamics.posterior import FusedMean
from planner.cem import CEM
from planner.policies import PlannerConfig
torch.set_num_threads(1)
loaded = load_model("models/pendulum"); m = loaded.model
pool = load_rollouts(["bags/pendulum_evidence"], m.network.resolution)
out = {{}}
for n in {sizes}:
    ev = build_evidence(m, select_rollouts(pool, n, 0), checkpoint_id=loaded.checkpoint_id)
    for posterior in ("sparse", "exact"):
        fused = FusedMean(*mean_snapshots(m, ev, posterior))
        cem = CEM(PlannerConfig(policy="cem").cem())
        objective = make_mean_objective(fused, ev.states[0])
        cem.plan(objective)
        times = []
        for _ in range(10):
            t = time.perf_counter(); cem.plan(objective); times.append(time.perf_counter() - t)
        out[f"{{posterior}}_{{n}}"] = {{"plan_ms_median": 1e3 * sorted(times)[5],
                                        "points_per_gp": fused.points_per_gp}}
print(json.dumps(out))
"""
    proc = subprocess.run(
        [sys.executable, "-c", code], check=True, capture_output=True, text=True, cwd=REPO
    )
    return json.loads(proc.stdout.strip().splitlines()[-1])


def bench_workers(sizes=((100, 10), (100, 20), (300, 20), (500, 20)), calls: int = 30) -> dict:
    """ROS-free: ms per scoring of N candidates x horizon H on the sparse means (50 rollouts,
    1 thread), by the planner alone and with one rollout worker (planner.workers) scoring half:
    the best of 3 rounds of ``calls`` each."""
    code = f"""
import json, time, torch
from gp_dynamics.data import load_rollouts, select_rollouts
from gp_dynamics.evidence import build_evidence
from gp_dynamics.model import load_model, mean_snapshots
from gp_dynamics.posterior import FusedMean
from planner.workers import RolloutWorkers
torch.set_num_threads(1)
loaded = load_model("models/pendulum"); m = loaded.model
pool = load_rollouts(["bags/pendulum_evidence"], m.network.resolution)
ev = build_evidence(m, select_rollouts(pool, 50, 0), checkpoint_id=loaded.checkpoint_id)
fused = FusedMean(*mean_snapshots(m, ev, "sparse"))
start = ev.states[0].to(fused.dtype)
workers = RolloutWorkers(1)
shared = workers.objective(fused, start)
out = {{}}
g = torch.Generator().manual_seed(0)
with torch.no_grad():
    for n, h in {list(sizes)}:
        actions = torch.rand(n, h, 1, generator=g) * 4 - 2
        shared(actions); fused.rollout_returns(start, actions)
        alone, split = [], []
        for _ in range(3):
            t = time.perf_counter()
            for _ in range({calls}):
                fused.rollout_returns(start, actions)
            alone.append((time.perf_counter() - t) / {calls})
            t = time.perf_counter()
            for _ in range({calls}):
                shared(actions)
            split.append((time.perf_counter() - t) / {calls})
        out[f"{{n}}x{{h}}"] = {{"alone_ms": 1e3 * min(alone), "one_worker_ms": 1e3 * min(split),
                               "speedup": min(alone) / min(split)}}
out["workers_lost"] = workers.counters["workers_lost"]
workers.close()
print(json.dumps(out))
"""
    proc = subprocess.run(
        [sys.executable, "-c", code], check=True, capture_output=True, text=True, cwd=REPO
    )
    return json.loads(proc.stdout.strip().splitlines()[-1])


def bench_methods(rollouts: int = 50, plans: int = 40) -> dict:
    """ROS-free: ms per plan of each planning method (live settings, sparse means, 1 thread),
    with the live budget (planner default) and without one, without and with a terminal value
    (gamma 0.97; its fit's seconds too), from encoded evidence states."""
    code = f"""
import json, time, torch, numpy as np
from gp_dynamics.data import load_rollouts, select_rollouts
from gp_dynamics.evidence import build_evidence
from gp_dynamics.model import load_model, mean_snapshots
from gp_dynamics.posterior import FusedMean
from planner.methods import METHODS, MethodPlanner
from planner.policies import PlannerConfig
torch.set_num_threads(1)
loaded = load_model("models/pendulum"); m = loaded.model
pool = load_rollouts(["bags/pendulum_evidence"], m.network.resolution)
ev = build_evidence(m, select_rollouts(pool, {rollouts}, 0), checkpoint_id=loaded.checkpoint_id)
fused = FusedMean(*mean_snapshots(m, ev, "sparse"))
from gp_dynamics.value import evidence_value
config = PlannerConfig(policy="cem")
out = {{}}
t = time.perf_counter()
value = evidence_value(fused, ev, 0.97)
out["value_fit_s"] = time.perf_counter() - t
from planner.actor import ActorConfig, PolicyRuntime, save_policy, train_policy
import tempfile, pathlib
t = time.perf_counter()  # decision times do not depend on how long the policy learned
trained = train_policy(fused, ev.states, [-2.0], [2.0], ActorConfig(updates=100))
out["policy_100_updates_s"] = time.perf_counter() - t
from planner.actor import load_policy
path = pathlib.Path(tempfile.mkdtemp()) / "policy"
save_policy(path, trained, {{}})
policy = load_policy(path)
for budget, terminal in [(b, v) for v in (None, value) for b in (config.plan_budget, None)]:
    fused.value = terminal
    for method in METHODS:
        planner = MethodPlanner(config.cem(), config.ilqr(), 1, seed=0)
        planner.policy = policy
        times = []
        for k in range({plans}):  # consecutive states of evidence rollouts, warm-started
            if k % 28 == 0:
                planner.reset()
            t = time.perf_counter()
            planner.plan(method, fused, ev.states[k].double().numpy(), budget)
            times.append(1e3 * (time.perf_counter() - t))
        key = f"{{method}}_{{'budget' if budget else 'unbounded'}}{{'_value' if terminal else ''}}"
        out[key] = {{"p50_ms": float(np.percentile(times, 50)),
                     "p95_ms": float(np.percentile(times, 95))}}
print(json.dumps(out))
"""
    proc = subprocess.run(
        [sys.executable, "-c", code], check=True, capture_output=True, text=True, cwd=REPO
    )
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _control_run(tmp: Path, name: str, extra: list[str], episodes: int, env: dict) -> dict:
    """One `dlgpd control --realtime` run (evidence draw 0, start seeds 0..episodes-1)."""
    out = tmp / f"control_{name}.json"
    subprocess.run(
        [str(REPO / "dlgpd"), "control", "--realtime", "--episodes", str(episodes)]
        + ["--evidence-seed", "0", "--bag", str(tmp / f"bag_{name}"), "--json", str(out)]
        + extra,
        check=True,
        capture_output=True,
        text=True,
        env=env,
        cwd=REPO,
    )
    return json.loads(out.read_text())


def _chain(record: dict, bag: Path) -> dict:
    """Where a control run's time went: the planner's frame ages (tick to plan start) and the
    bag's per-frame chain from the senders' times (`dlgpd bag info`)."""
    from recording.info import bag_info

    ages = [e.get("planner_times_us", {}) for e in record["episodes"]]
    return {
        "frame_age_us_p95": max((a.get("frame_age_us_p95", -1) for a in ages), default=-1),
        "chain_ms": bag_info(bag).get("latency", {}),
    }


def bench_live_methods(episodes: int = 3) -> dict:
    """Real-time control latency, deadline misses and returns of each planning method (50
    rollouts of standard evidence, the live graph at 20 Hz)."""
    from planner.policies import METHODS

    subprocess.run([str(REPO / "tools" / "make_bags.sh"), "pendulum_evidence"], check=True)
    tmp = Path(tempfile.mkdtemp(prefix="dlgpd-methods-"))
    env = os.environ | {"ROS_DOMAIN_ID": "232"}
    out = {}
    policy = tmp / "policy"  # method policy: learned on the same evidence draw (0)
    subprocess.run(
        [str(REPO / "dlgpd"), "train-policy", "--model", "models/pendulum", "--evidence"]
        + ["bags/pendulum_evidence", "--evidence-seed", "0", "--out", str(policy)],
        check=True,
        capture_output=True,
        cwd=REPO,
    )
    # each method as configured (planning ahead), then the previous way as the yardstick: plans
    # between frame and command (--no-plan-ahead)
    runs = [(m, [m]) for m in METHODS] + [
        (f"{m}_no_plan_ahead", [m, "--no-plan-ahead"]) for m in ("cem_ilqr", "ilqr")
    ]
    # the shipped D2E model: its policy, and each planner on its recurrent GP in the planner
    # node with the policy's critic as terminal value (no gp_dynamics, no plan ahead)
    d2e = ["--model", "models/d2e_pendulum", "--policy", "models/d2e_pendulum/policy"]
    runs += [(f"d2e_{m}", [m, *d2e]) for m in METHODS]
    for name, (method, *options) in runs:
        extra = ["--max-rollouts", "50", "--method", method, *options]
        extra += (
            ["--policy", str(policy)] if method == "policy" and "--policy" not in options else []
        )
        r = _control_run(tmp, name, extra, episodes, env)
        out[name] = {
            "latency_ms": r["latency_ms"],
            "deadline_misses": r["deadline_misses"],
            "mean_return": r["mean_return"],
            "successes": r["successes"],
            "episodes": episodes,
            "decide_us_p95": max(
                e.get("planner_times_us", {}).get("decide_us_p95", -1) for e in r["episodes"]
            ),
            "plans_ahead": sum(e.get("plans_ahead") or 0 for e in r["episodes"]),
            "ahead_us_p95": max(
                e.get("planner_times_us", {}).get("ahead_us_p95", -1) for e in r["episodes"]
            ),
        } | _chain(r, tmp / f"bag_{name}")
        print(f"  {name}: {out[name]}", flush=True)
    shutil.rmtree(tmp, ignore_errors=True)
    return out | {
        "target": "p95 <= 40 ms for every method, ilqr <= 15 ms, no missed deadlines; policy: "
        "decision p95 <= 2 ms (d2e_*: the shipped D2E model, the same targets)"
    }


def bench_control(sizes=(25, 50, 100, 200), episodes: int = 3) -> dict:
    """Real-time control latency and deadline misses against evidence size; swap times."""
    subprocess.run([str(REPO / "tools" / "make_bags.sh"), "pendulum_evidence"], check=True)
    tmp = Path(tempfile.mkdtemp(prefix="dlgpd-control-"))
    env = os.environ | {"ROS_DOMAIN_ID": "231"}
    curve = {}
    for n in sizes:
        r = _control_run(tmp, f"{n}", ["--max-rollouts", str(n)], episodes, env)
        curve[str(n)] = {
            "latency_ms": r["latency_ms"],
            "deadline_misses_per_episode": r["deadline_misses"] / episodes,
            "mean_return": r["mean_return"],
            "successes": r["successes"],
            "episodes": episodes,
            "decide_us_p95": max(
                e.get("planner_times_us", {}).get("decide_us_p95", -1) for e in r["episodes"]
            ),
        }
        print(f"  {n} rollouts: {curve[str(n)]}", flush=True)
    # swap times through the service, against a serving graph
    serve = subprocess.Popen(
        [
            str(REPO / "dlgpd"),
            "control",
            "--episodes",
            "0",
            "--serve",
            "--bag",
            str(tmp / "bag_swap"),
        ],
        env=env,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    swaps: dict[str, list[float]] = {}
    try:
        for line in serve.stdout:
            if "graph keeps running" in line:
                break
        # plain, then with the hyperparameter refit (30 steps on refit_points transitions)
        for refit, n in [(r, n) for r in (0, 30) for n in (50, 200, 50, 200)]:
            proc = subprocess.run(
                [
                    str(REPO / "dlgpd"),
                    "swap-evidence",
                    "--bags",
                    "pendulum_evidence",
                    "--max-rollouts",
                    str(n),
                    "--refit-steps",
                    str(refit),
                ],
                check=True,
                capture_output=True,
                text=True,
                env=env,
                cwd=REPO,
            )
            seconds = float(proc.stdout.split(" in ")[1].split(" s")[0])
            key = str(n) if not refit else f"{n}_refit{refit}"
            swaps.setdefault(key, []).append(seconds)
    finally:
        serve.terminate()
        serve.wait(timeout=30)
    shutil.rmtree(tmp, ignore_errors=True)
    return {
        "realtime_curve": curve,
        "target": "p95 <= 50 ms with 50 rollouts, no missed deadlines",
        "swap_seconds": swaps,
        "plan_ms_rosfree": _plan_times([50, 200]),
    }


def bench_play(seconds: float = 20.0, rates=(1, 5, 10, 25, 50, 100, 200)) -> dict:
    """`dlgpd bag play` timing fidelity: inter-message interval error at rate 1 (64x64 images
    at 20 Hz, received by a subscriber in this process) and the highest rate it sustains (>= 95% of the
    requested message rate, nothing lost)."""
    import io
    import threading

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    from dlgpd_bringup.play_cmd import play
    from recording.bag import BagWriter, TopicSpec, qos_dict
    from recording.play import PlayOptions
    from recording.types import typestore

    domain = 97
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    tmp = Path(tempfile.mkdtemp(prefix="bench_play_"))
    store = typestore()
    ImageT, Header, Time = (
        store.types[k]
        for k in ("sensor_msgs/msg/Image", "std_msgs/msg/Header", "builtin_interfaces/msg/Time")
    )
    rng = np.random.default_rng(0)
    frames = int(seconds * 20)
    bag = tmp / "images"
    spec = TopicSpec("/camera/image_raw", "sensor_msgs/msg/Image", (qos_dict(depth=1000),))
    with BagWriter(bag, [spec]) as writer:
        for k in range(frames):
            msg = ImageT(
                header=Header(
                    stamp=Time(sec=k // 20, nanosec=(k % 20) * 50_000_000), frame_id="c"
                ),
                height=64,
                width=64,
                encoding="rgb8",
                is_bigendian=0,
                step=192,
                data=rng.integers(0, 256, 64 * 64 * 3, dtype=np.uint8),
            )
            writer.write(spec.name, store.serialize_cdr(msg, spec.msgtype), k * 50_000_000)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node("bench_play_listener", context=context)
    arrivals: list[float] = []
    node.create_subscription(
        Image,
        "/camera/image_raw",
        lambda _msg: arrivals.append(time.perf_counter()),
        QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE),
    )
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    running = True

    def spin():
        while running:
            executor.spin_once(timeout_sec=0.05)

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    result: dict = {"frames": frames, "frame_rate_hz": 20}
    try:
        for rate in rates:
            arrivals.clear()
            played = play(bag, PlayOptions(rate=float(rate)), delay=3.0, out=io.StringIO())
            time.sleep(1.0)
            received = len(arrivals)
            requested = 20.0 * rate
            achieved = frames / played.wall_seconds
            entry = {
                "requested_msgs_s": requested,
                "achieved_msgs_s": round(achieved, 1),
                "received": received,
                "publish_lateness_p95_ms": round(played.lateness_p95(), 2),
            }
            if rate == 1 and received == frames:
                # inter-message timing: received intervals against the recorded 50 ms
                error = np.diff(np.asarray(arrivals)) - 0.05
                entry["interval_error_p95_ms"] = round(
                    float(np.percentile(np.abs(error), 95)) * 1e3, 2
                )
                result["timing_error_p95_ms_rate1"] = entry["interval_error_p95_ms"]
            result[f"rate_{rate}"] = entry
            sustained = received == frames and achieved >= 0.95 * requested
            if sustained:
                result["max_sustained_image_msgs_s"] = requested
            else:
                break
    finally:
        running = False
        thread.join(timeout=2)
        node.destroy_node()
        context.try_shutdown()
        shutil.rmtree(tmp, ignore_errors=True)
    return result


def main(argv: list[str]) -> int:
    benches = {
        "render": bench_render,
        "explore": bench_explore,
        "recorder": bench_recorder,
        "train": bench_train,
        "control": bench_control,
        "methods": bench_methods,
        "workers": bench_workers,
        "live_methods": bench_live_methods,
        "play": bench_play,
        "recipe_study": bench_recipe_study,
        "recipe_confirm": bench_recipe_confirm,
        "recipe_aliasing": bench_recipe_aliasing,
    }
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__)
        return 0
    unknown = [a for a in argv if a not in benches]
    if unknown:
        print(f"bench: unknown benchmark(s) {', '.join(unknown)}; known: {', '.join(benches)}")
        return 2
    wanted = argv or [
        "explore",
        "render",
        "recorder",
        "train",
        "control",
        "methods",
        "workers",
        "live_methods",
        "play",
    ]
    results = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    results["machine"] = {
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    for name in wanted:
        print(f"bench {name} ...", flush=True)
        results[name] = benches[name]()
        print(json.dumps(results[name], indent=2), flush=True)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=2))
    print(f"results written to {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
