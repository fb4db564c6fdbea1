"""Open-loop policies without a model: uniform random exploration and zero effort."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

POLICIES = ("random", "zero", "cem")
# planning methods of policy cem (planner.methods); policy: a learned actor (planner.actor)
METHODS = ("cem", "ilqr", "cem_ilqr", "policy")


# The part of a realtime sim's period that dlgpd control --realtime keeps back from the planner's
# deadline: the frame's render before its tick is heard, the command's publishing and transport,
# the sim's wake-up, and the latency target (a command within 40 ms of its frame at 20 Hz;
# README, "Deadlines").
DEADLINE_MARGIN = 0.010


@dataclass(frozen=True)
class PlannerConfig:
    """planner node parameters; offline tools read the same YAML into this dataclass."""

    policy: str = "random"
    seed: int = 0
    action_dim: int = 1
    action_low: float = -2.0
    action_high: float = 2.0
    # cem: plans on the snapshot published by the gp_dynamics node. Horizon 10 with the terminal
    # value (gp_dynamics value_gamma) carrying what lies beyond: a 30-step open-loop plan near the
    # unstable top amplifies the model's small errors (the frame-code models swung up and fell),
    # and 10 holds the default recipe's models best; the stacked-frame models (--config stacked)
    # need 15 (at 10 they can fall into the hanging trap; docs/NOTEBOOK.md, "Planning horizon"). A task
    # may set its own (sim_bridge Task.plan_horizon: the cart-pole's 20), which dlgpd control,
    # evaluate and yardstick pass on.
    horizon: int = 10
    # iCEM-style: few candidates, many iterations, kept elites, smooth noise. On this 2-core
    # machine one 300-candidate iteration costs ~18 ms, so 300 x 5 ran 1 iteration in the 35 ms
    # budget; 100 candidates cost ~8 ms per iteration (README, "Planning methods").
    candidates: int = 100
    elites: int = 10
    iterations: int = 10
    min_std: float = 0.01
    warm_start: bool = True
    keep_elites: int = 5
    noise_beta: float = 2.0
    corners: bool = False  # CEMConfig.corners; on when planning on labels (labels_corners)
    dynamics: str = "gp_dynamics"
    method: str = "cem_ilqr"  # CEM proposes, iLQR refines (README, "Planning methods")
    ilqr_iterations: int = 2
    terminal_weight: float = 0.0
    coast_steps: int = 0
    value_along: float = 0.0  # off: it traps the heavier pole (README, "The value along the plan")
    # the terminal value's prior weight (ValueConfig.eps): below it the prior outweighs the data
    # at the start, and the plan runs without the value (README, "Where the value knows nothing")
    value_support: float = 1e-3
    plan_budget: float = 0.035  # 20 Hz: 50 ms per step, ~5 ms transport and encoding
    # realtime sims: a frame's command is due this long after its /clock tick; each plan gets at
    # most what is left of it (README, "Deadlines"); 0 = off (lockstep has no deadline);
    # dlgpd control --realtime sets the sim's period minus DEADLINE_MARGIN
    deadline: float = 0.0
    # plan each next step ahead, after its command, from the predicted next latent; the next
    # latent then gets the prepared action plus its feedback correction (planner.methods):
    # frame-to-command latency p95 35 -> 14 ms live (cem_ilqr) at the same returns (README,
    # "Planning ahead")
    plan_ahead: bool = True
    ahead_radius: float = 1.0  # latent units: a farther latent is planned from itself
    budget_quantile: float = 0.0  # planner.budget.BudgetTracker; 0 = off (README)
    latent_timeout: float = 0.25
    dynamics_timeout: float = 1.5
    threads: int = 1
    # worker processes that score a share of CEM's candidates on the other cores while the
    # planner scores the rest (planner.workers; README, "Rollout workers"); 0 = none
    rollout_workers: int = 0
    policy_file: str = ""  # method policy: the actor (dlgpd train-policy), .safetensors
    # a d2e model folder: cem, ilqr and cem_ilqr plan on its recurrent GP's means from the
    # lag-stacked state (no gp_dynamics; policy_file's critic, if any, is the terminal value)
    world_model: str = ""

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}, got {self.policy!r}")
        if self.action_dim < 1:
            raise ValueError(f"action_dim must be >= 1, got {self.action_dim}")
        if not self.action_low < self.action_high:
            raise ValueError(
                f"action_low must be < action_high, got {self.action_low} >= {self.action_high}"
            )
        if not self.latent_timeout > 0 or not self.dynamics_timeout > 0:
            raise ValueError("latent_timeout and dynamics_timeout must be > 0 s")
        if self.plan_budget < 0:
            raise ValueError(f"plan_budget must be >= 0 s, got {self.plan_budget}")
        if not self.ahead_radius > 0:
            raise ValueError(f"ahead_radius must be > 0, got {self.ahead_radius}")
        if self.deadline < 0:
            raise ValueError(f"deadline must be >= 0 s, got {self.deadline}")
        if not 0 <= self.budget_quantile <= 1:
            raise ValueError(f"budget_quantile must be in [0, 1], got {self.budget_quantile}")
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")
        if self.rollout_workers < 0:
            raise ValueError(f"rollout_workers must be >= 0, got {self.rollout_workers}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.coast_steps < 0:
            raise ValueError(f"coast_steps must be >= 0, got {self.coast_steps}")
        if self.terminal_weight < 0:
            raise ValueError(f"terminal_weight must be >= 0, got {self.terminal_weight}")
        if self.value_along < 0:
            raise ValueError(f"value_along must be >= 0, got {self.value_along}")
        if self.value_support < 0:
            raise ValueError(f"value_support must be >= 0, got {self.value_support}")
        if self.method == "policy" and not self.policy_file:
            raise ValueError("method policy needs policy_file (learn one: dlgpd train-policy)")
        if self.ilqr_iterations < 1:
            raise ValueError(f"ilqr_iterations must be >= 1, got {self.ilqr_iterations}")
        if self.policy == "cem":
            self.cem()  # validates the CEM settings

    def ilqr(self):
        from planner.ilqr import ILQRConfig

        return ILQRConfig(
            horizon=self.horizon,
            iterations=self.ilqr_iterations,
            action_low=self.action_low,
            action_high=self.action_high,
            warm_start=self.warm_start,
        )

    def cem_size(self) -> str:
        """The CEM's size as help texts and the report quote it: "100 x <= 10, horizon 10"."""
        return f"{self.candidates} x <= {self.iterations}, horizon {self.horizon}"

    def cem(self):
        from planner.cem import CEMConfig

        return CEMConfig(
            horizon=self.horizon,
            candidates=self.candidates,
            elites=self.elites,
            iterations=self.iterations,
            min_std=self.min_std,
            warm_start=self.warm_start,
            keep_elites=self.keep_elites,
            noise_beta=self.noise_beta,
            corners=self.corners,
            action_low=self.action_low,
            action_high=self.action_high,
        )


DESCRIPTIONS = {
    "policy": f"one of {POLICIES}",
    "seed": "seed of the random policy: the action for a frame is drawn from (seed, the frame's "
    "stamp), so the same seed and sim clock give the same actions",
    "action_dim": "number of actuated joints",
    "action_low": "lower torque limit (N m)",
    "action_high": "upper torque limit (N m)",
    "horizon": "cem: planning horizon (steps)",
    "candidates": "cem: action sequences sampled per iteration",
    "elites": "cem: best sequences that refit the sampling distribution",
    "iterations": "cem: at most this many iterations per control step",
    "min_std": "cem: stop early when the first action's elite std is at most this",
    "warm_start": "cem: start from the previous plan shifted by one step",
    "keep_elites": "cem: the best this many sequences of an iteration join the next one's "
    "samples (and, shifted, the next control step's first iteration), as in iCEM",
    "noise_beta": "cem: exponent of the sampling noise's 1/f^beta power spectrum (0: white; 2: "
    "smooth, temporally correlated action sequences, as in iCEM)",
    "corners": "cem: every iteration also scores the action box's corners held for the whole "
    "horizon (full torque one way, the other way, ...), which random samples around the mean "
    "almost never reach; dlgpd turns it on when planning on labels (--success-model)",
    "dynamics": "cem: name of the gp_dynamics node whose ~/snapshot and ~/evidence are used",
    "method": "cem: the planning method on the GP snapshot, cem | ilqr | cem_ilqr (CEM "
    "proposes, iLQR refines) | policy (the actor of policy_file, no planning); changeable while the node runs (ros2 param set /planner method "
    "ilqr), effective from the next plan",
    "ilqr_iterations": "ilqr, cem_ilqr: at most this many iLQR iterations per control step",
    "terminal_weight": "cem, ilqr: a plan's predicted return adds this many times the reward of "
    "its final state (after the coast steps) at rest",
    "coast_steps": "cem, ilqr: after the planned horizon, this many steps at zero action are "
    "predicted and their rewards added (a look-ahead that knows the final velocity; the learned "
    "terminal value is gp_dynamics' value_gamma)",
    "value_along": "cem, cem_ilqr: with a terminal value (gp_dynamics value_gamma), a plan's "
    "predicted return also adds this times the mean terminal value of its intermediate states, "
    "so reaching better states sooner counts (against plans that postpone their effort to the "
    "horizon's end on thin evidence); iLQR's own cost ignores it, cem_ilqr's choice between the "
    "two plans uses it (0 = off)",
    "value_support": "cem: a plan runs without the terminal value when the value's support at its "
    "start (kernel mass of the evidence states near it) is below this: there the value is its "
    "flat prior, and ranking plans by it made them postpone their effort on thin evidence; the "
    "counter plans_without_value says how often (0 = always use the value)",
    "plan_budget": "cem: seconds of planning per control step; CEM stops early rather than "
    "overrun it (0 = always run every iteration)",
    "deadline": "cem: seconds after a frame's /clock tick by which its command must be out (a "
    "realtime sim_bridge applies the newest command at the next tick: dlgpd control --realtime "
    f"sets 1 / rate minus {DEADLINE_MARGIN * 1e3:.0f} ms); a plan gets at most what is left of it "
    "when its latent arrives, so a frame delayed on its way here is planned shorter instead of "
    "answered late (0 = off)",
    "plan_ahead": "cem: plan each next step ahead, right after this step's command, from the "
    "latent the GP mean predicts for it (with plan_budget); the next latent then gets that "
    "plan's first action plus its iLQR feedback gain times the latent's deviation from the "
    "prediction, so no plan runs between frame and command (counters plans_ahead, "
    "plans_ahead_refused; ahead_us_p95 the time of the plans made ahead, ahead_deviation_p95 "
    "the latents' distance from their predictions)",
    "ahead_radius": "cem, plan_ahead: a latent farther than this from its prediction (Euclidean, "
    "in latent units) is planned from itself",
    "budget_quantile": "cem: > 0 makes plan_budget bound whole plans, not only the optimisers' "
    "iterations: this quantile of the recent plans' excess over their optimisers' share is kept "
    "back from the next plan (0 = off)",
    "latent_timeout": "cem: seconds without a latent after which zero effort is commanded",
    "dynamics_timeout": "cem: seconds without a gp_dynamics heartbeat after which the planner "
    "holds zero effort",
    "threads": "cem: torch threads for planning",
    "rollout_workers": "cem: worker processes that score a share of CEM's candidates on other "
    "cores while the planner scores the rest (a lost one is logged and its share scored here); "
    "0 = none",
    "policy_file": "cem: a latent policy learned in imagination (dlgpd train-policy; "
    "NAME.safetensors + NAME.json) for method policy; '' = none",
    "world_model": "cem: a d2e model folder (dlgpd train --config d2e): methods cem, ilqr and "
    "cem_ilqr plan on its recurrent GP's means from the lag-stacked state, with policy_file's "
    "critic as terminal value when one is set; no gp_dynamics is needed (dlgpd control turns "
    "plan_ahead off for a world model unless asked: live it cost swing-ups); '' = none",
}


def labels_corners(corners: bool | None, labels: bool) -> bool | None:
    """The CEM's ``corners`` for a run: the user's choice when given (True / False), else on
    when planning on a success model's log p and the planner default otherwise. Next to hanging
    log p is shallow and CEM settled on a small push-and-return where holding full torque
    scored higher (the pendulum never left the bottom: labels 6/9 -> 9/9 with corners); on a
    dense reward the corners gained nothing on the pendulum and lost swing-ups on the
    cart-pole's perfect model (README, "Planning on labels")."""
    if corners is not None:
        return corners
    return True if labels else None


class RandomPolicy:
    """Actions ~ U(low, high), i.i.d. per frame: a pure function of the seed and the frame's
    stamp (not of a stream position), so a lost, late or repeated frame changes no other
    action, and a recording is a function of its seed whatever the machine load."""

    name = "random"

    def __init__(self, config: PlannerConfig) -> None:
        self._config = config

    def act(self, stamp_ns: int = 0) -> np.ndarray:
        c = self._config
        rng = np.random.default_rng([c.seed, int(stamp_ns)])
        return rng.uniform(c.action_low, c.action_high, size=c.action_dim)


class ZeroPolicy:
    """Always zero effort."""

    name = "zero"

    def __init__(self, config: PlannerConfig) -> None:
        self._dim = config.action_dim

    def act(self, stamp_ns: int = 0) -> np.ndarray:
        return np.zeros(self._dim)


def make_policy(config: PlannerConfig) -> RandomPolicy | ZeroPolicy:
    """The model-free policies (cem is run by the node on gp_dynamics snapshots)."""
    return RandomPolicy(config) if config.policy == "random" else ZeroPolicy(config)
