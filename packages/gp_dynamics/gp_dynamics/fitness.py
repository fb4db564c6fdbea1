"""Is a trained model fit for control? A verdict from recorded data alone (no simulator).

The transition GPs, conditioned on 50 rollouts, roll their mean forward open loop from three
encoded observations of each judged episode (its first step, the last that leaves a full
horizon, and between) with the recorded actions (``training.validate``). A model whose latent
prediction drifts within a planning-relevant horizon misleads the planner whatever the
optimiser. The rule uses only images, actions and rewards, so it applies to a real robot's
recordings as well.

Which episodes are judged matters more than the threshold. ``dlgpd train`` used to judge the
10 held-out episodes alone; that estimate is too noisy: a retrain that swings up 0/9 scored
0.163 on them, where any 150 other episodes (of its own bag, two other bags, or 15 disjoint
sets of 10 from a fourth: 0.29-0.65) put it at 0.42-0.53. So the verdict now judges
``VERDICT_EPISODES`` episodes outside the GP's evidence: the held-out ones plus training
episodes the GPs were not conditioned on (the transition GP predicts them open loop from
evidence it has not seen them in; the encoder has, which measured no advantage: the same
models judged on 150 episodes of a bag none of them trained on score within 0.03 of it when
they are good and within 0.09 when they are bad, not lower on the whole). On such sets the 15
models of issue 15 with a known outcome fall into two groups: every one at or above 0.41
failed (9 swung up 0/9; 2 failed their first two trials and were stopped), the four below
0.24 scored 0.12 (the shipped model, 9/9), 0.21 (7/9), 0.24 (8/9) and 0.20 (3/9: the one this
rule misjudges; the evidence draw does not explain it). The latent threshold sits between the
groups. Three later runs on freshly recorded bags agree with it: 0.338 (5/9, unfit), 0.291
(9/9, fit), 0.469 (3/9, unfit).

The reward GP is judged too (from 2026-12-17; records that carry the judged rewards' spread,
``reward_std``): its open-loop RMSE at the horizon, in units of that spread, must be <=
``MAX_REWARD_RMSE``. The planner maximises predicted reward, so a reward prediction that drifts
misleads it even when the latent does not: ``train_s81`` seed 1 (latent 0.245, image 0.0147:
fit by the two other numbers) swung up 6/9 and its reward drifts 0.51 spreads on its verdict set
and 0.68 on ``bags/pendulum_evidence``, which it never saw; the models that control drift
0.09-0.11 there (the shipped model, ``train_s81`` seed 0, the ``train_s41`` R2 model) and
the 0/9 ``train_s82`` seed 0 1.37. The limit (0.25 at first) sat in that gap; it was set after
seeing these five models, so the next runs were its test, and it failed it once: of the ten
position-and-difference runs of issue 15's study (``--frame-code 2``; README "Training"), eight
swing up >= 8/9 and drift 0.064-0.084 spreads on their verdict sets, the two that do not (2/9
and 0/9, both hanging near the bottom) drift 0.251 and 0.245 - the second judged fit by 0.25.
The limit is 0.15 since (2026-12-20), inside the gap between every model seen to control (at
most 0.11) and every one seen to fail by its reward (at least 0.245); set after seeing them, so
again the next runs are its test - and it failed it: of the confirmation's first six runs
(``train_s94``/``train_s95`` seeds 0-2, README "Training"), all swing up 9/9 and one,
``train_s95`` seed 2, drifts 0.266 spreads (its position code is a figure eight).

So from 2026-12-21 the verdict judges the planner's decisions instead of the reward's drift
(``training.decision_error``): the planner compares the predicted returns of action sequences
from one state, so what matters is whether the model gets the *differences* of returns right,
not whether its absolute reward stays close along a drifting latent. Recorded data has no two
sequences from one state, so each ``horizon``-step segment is paired with the segments of other
episodes whose start observation is closest in pixels; the error is the RMS of predicted minus
recorded return differences over the pairs, in units of the recorded differences' spread, and
must be <= ``MAX_DECISION_ERROR`` = 0.5 (off by at most half of what is at stake). On the verdict
sets (``dlgpd judge --verdict-set``) the six confirmation runs score 0.138-0.199 except the
figure eight's 0.466 (all 9/9); the two ``train_s91`` runs re-trained for this (seed 1, the
study's 2/9 model, the same checkpoint; seed 3, a different checkpoint than the study's,
which swings up 6/9 with full planner iterations) score 0.534 and 0.672. The limit was set
after seeing these eight, with a thin gap (0.466 against 0.534), so the confirmation's seeds
3-4, trained after it was fixed, are its test. Records without the number are judged by the
reward rule (``REWARD_RULE``) until re-judged. The test: all four swing up 9/9, three judged fit
(0.118-0.150) and one not (``train_s95`` seed 3: latent 0.411 and decision 0.542, another
figure-eight code) - a wrong NOT FIT again, by both limits; no model this rule judged fit has
failed so far.

From 2026-12-22 the verdict also asks where such a code crosses itself
(``training.reward_aliasing``): each observation's nearest encoder means among other episodes'
observations should have similar recorded rewards; a pair more than 1.5 reward spreads apart is
one code for two states the task tells apart, and at most ``MAX_REWARD_ALIASING`` of the pairs
may be such aliases. Ground truth shows what it catches: ``train_s91`` seed 1 (2/9, re-trained
to the same checkpoint) codes the hanging pole at rest (-150 deg) like the pole at rest 34 deg
from upright (its planner thinks it is nearly done and holds still), 0.143 % of its pairs;
``train_s95`` seed 3 (9/9) has none - its open-loop drift, which failed both limits above, is
largest from the top at 6.5 rad/s, a state a swing-up never plans through - and neither has
the shipped model. Records that carry the aliasing are judged by it, with the drift limits
loosened to ``ALIAS_MAX_LATENT_RMSE`` and ``ALIAS_MAX_DECISION_ERROR`` (a self-crossing code
raises the drift everywhere; the aliasing says whether the crossing matters); older records keep
the decision rule (``DECISION_RULE``). Set after seeing these models, like every limit before
it: the next runs are its test. It is density-dependent: on 8 episodes the shipped model's own
rewards alias 1.3 % of the pairs (nearest codes of other episodes are then other states), so it
needs the verdict set's 150 episodes (``dlgpd judge --bags`` says when it got fewer).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

# Thresholds (normalised latent units, pixel intensity in [0, 1]) at the validation horizon, on
# VERDICT_EPISODES episodes outside the GP evidence.
MAX_LATENT_RMSE = 0.3
MAX_IMAGE_MAE = 0.02
# the reward GP's open-loop RMSE at the horizon, in units of the judged rewards' standard
# deviation (records that carry it: trained or judged from 2026-12-17 on)
MAX_REWARD_RMSE = 0.15
# the planner-decision error (``training.decision_error``): RMS error of the predicted return
# differences of recorded action sequences from similar observations, in units of their true
# spread; records that carry it (from 2026-12-21) are judged by it instead of the reward RMSE
MAX_DECISION_ERROR = 0.5
# the reward aliasing (``training.reward_aliasing``): the fraction of latent-neighbour pairs of
# observations (each one's ALIAS_NEIGHBOURS nearest among other episodes') whose recorded rewards
# are more than ALIAS_GAP reward spreads apart; records that carry it (from 2026-12-22) are
# judged by it, with the looser drift limits below (a code that crosses itself raises the drift
# everywhere; where it crosses is what matters)
MAX_REWARD_ALIASING = 0.0005
ALIAS_NEIGHBOURS = 5
ALIAS_GAP = 1.5
ALIAS_MAX_LATENT_RMSE = 0.45
ALIAS_MAX_DECISION_ERROR = 0.6
VERDICT_EPISODES = 150
RULE = (
    f"open-loop prediction of up to {VERDICT_EPISODES} recorded episodes outside the GP "
    f"evidence at the validation horizon: normalised latent RMSE <= {ALIAS_MAX_LATENT_RMSE}, "
    f"decoded-image MAE <= {MAX_IMAGE_MAE} and the planner-decision error (predicted minus "
    "recorded return differences of action sequences from similar observations) <= "
    f"{ALIAS_MAX_DECISION_ERROR} x the recorded differences' spread; and at most "
    f"{MAX_REWARD_ALIASING:.2%} of the observations' latent-neighbour pairs (other episodes) "
    f"with recorded rewards more than {ALIAS_GAP} reward spreads apart (reward aliasing)"
)
# Records with the decision error but without the aliasing (trained 2026-12-21..22).
DECISION_RULE = (
    f"open-loop prediction of up to {VERDICT_EPISODES} recorded episodes outside the GP "
    f"evidence at the validation horizon: normalised latent RMSE <= {MAX_LATENT_RMSE}, "
    f"decoded-image MAE <= {MAX_IMAGE_MAE} and the planner-decision error (predicted minus "
    "recorded return differences of action sequences from similar observations) <= "
    f"{MAX_DECISION_ERROR} x the recorded differences' spread (a record without the reward "
    "aliasing: `dlgpd judge --verdict-set --write` judges it by today's rule)"
)
# Records without the decision error (trained 2026-12-17..21): the reward's drift instead.
REWARD_RULE = (
    f"open-loop prediction of up to {VERDICT_EPISODES} recorded episodes outside the GP "
    f"evidence at the validation horizon: normalised latent RMSE <= {MAX_LATENT_RMSE}, "
    f"decoded-image MAE <= {MAX_IMAGE_MAE} and the reward's RMSE <= {MAX_REWARD_RMSE} x the "
    "rewards' standard deviation (a record without the decision error: `dlgpd judge "
    "--verdict-set --write` judges it by today's rule)"
)
# Records written before the verdict set existed: the 10 held-out episodes, judged by the
# thresholds of that time.
LEGACY_MAX_LATENT_RMSE = 0.2
LEGACY_RULE = (
    f"open-loop prediction of the held-out episodes at the validation horizon: normalised "
    f"latent RMSE <= {LEGACY_MAX_LATENT_RMSE} and decoded-image MAE <= {MAX_IMAGE_MAE} (an "
    "older record: judged on its few held-out episodes only; `dlgpd judge` re-judges it)"
)


def drift_limits(
    decision_error: float | None, reward_aliasing: float | None
) -> tuple[float, float]:
    """(latent RMSE limit, decision-error limit) of the rule a record is judged by: the looser
    ones where both the decision error and the reward aliasing are known (today's rule)."""
    if decision_error is not None and reward_aliasing is not None:
        return ALIAS_MAX_LATENT_RMSE, ALIAS_MAX_DECISION_ERROR
    return MAX_LATENT_RMSE, MAX_DECISION_ERROR


def margin(
    latent_rmse: float,
    image_mae: float,
    reward_rmse: float | None = None,
    decision_error: float | None = None,
    reward_aliasing: float | None = None,
) -> float:
    """The verdict's worst normalised number: the largest of each over its limit (<= 1: fit;
    lower is better); with the reward aliasing and the decision error known, today's rule's
    four; the decision error's when known, else the reward's (in reward spreads) when known.
    Checkpoint selection and candidates rank by latent and image; ``--retries`` by all."""
    max_latent, max_decision = drift_limits(decision_error, reward_aliasing)
    worst = max(latent_rmse / max_latent, image_mae / MAX_IMAGE_MAE)
    if decision_error is not None:
        worst = max(worst, decision_error / max_decision)
        if reward_aliasing is not None:
            worst = max(worst, reward_aliasing / MAX_REWARD_ALIASING)
        return worst
    return worst if reward_rmse is None else max(worst, reward_rmse / MAX_REWARD_RMSE)


# A fit verdict is necessary, not sufficient: retrains it judged fit have failed to control.
FIT_CAVEAT = (
    "open-loop prediction and the planner-decision check are good, which control needs but "
    "which does not promise it (issue 15: the checks were set on a few dozen models, and "
    'earlier limits misjudged later runs both ways; README "Training"): evaluate before '
    "relying on the model"
)


@dataclass(frozen=True)
class Verdict:
    fit: bool
    reasons: tuple[str, ...]  # why not (empty when fit)
    latent_rmse: float
    image_mae: float
    horizon: int
    rule: str = RULE
    max_latent_rmse: float = MAX_LATENT_RMSE
    reward_rmse: float | None = None  # open-loop, in rewards' standard deviations (if known)
    decision_error: float | None = None  # training.decision_error (if known; then it rules)
    reward_aliasing: float | None = None  # training.reward_aliasing (if known; then it rules)
    max_decision_error: float = MAX_DECISION_ERROR

    def as_dict(self) -> dict:
        return asdict(self) | {"reasons": list(self.reasons)}

    def summary(self) -> str:
        head = "FIT for control" if self.fit else "NOT FIT for control"
        numbers = (
            f"latent RMSE h{self.horizon} {self.latent_rmse:.3f} (max {self.max_latent_rmse}), "
            f"image MAE h{self.horizon} {self.image_mae:.4f} (max {MAX_IMAGE_MAE})"
        )
        if self.decision_error is not None:
            numbers += (
                f", decision error h{self.horizon} {self.decision_error:.3f} (max "
                f"{self.max_decision_error})"
            )
            if self.reward_aliasing is not None:
                numbers += (
                    f", reward aliasing {self.reward_aliasing:.3%} of latent-neighbour pairs "
                    f"(max {MAX_REWARD_ALIASING:.2%})"
                )
            if self.reward_rmse is not None:
                numbers += f", reward RMSE {self.reward_rmse:.3f} reward spreads (not judged)"
        elif self.reward_rmse is not None:
            numbers += (
                f", reward RMSE h{self.horizon} {self.reward_rmse:.3f} reward spreads (max "
                f"{MAX_REWARD_RMSE})"
            )
        if self.fit:
            return f"{head}: {numbers}; {FIT_CAVEAT}"
        return f"{head}: {numbers}; {'; '.join(self.reasons)}"


def verdict(validation: dict) -> Verdict:
    """The verdict on ``training.validate``'s record (its ``verdict_set`` when it has one, else
    the older held-out-only numbers and thresholds); unfit when the record is missing."""
    if not validation or not validation.get("latent_rmse"):
        return Verdict(
            False,
            ("no held-out validation (too few episodes to hold any out)",),
            float("nan"),
            float("nan"),
            0,
        )
    judged = validation.get("verdict_set")
    plateau = validation.get("plateau_check") or {}
    if judged and plateau.get("stuck"):
        numbers = judge_record(judged)
        stuck = (
            f"training stopped after epoch {plateau['epoch']}: the reconstruction was stuck on a "
            f"plateau ({plateau_summary(plateau)}): retrain with another --seed (or --retries)"
        )
        return replace(numbers, fit=False, reasons=(stuck, *numbers.reasons))
    if judged:
        return judge_record(judged)
    return judge(
        validation["latent_rmse"][-1],
        validation["image_mae"][-1],
        validation["horizon"],
        LEGACY_MAX_LATENT_RMSE,
        LEGACY_RULE,
    )


def plateau_summary(plateau: dict) -> str:
    """A plateau check's numbers (``training.plateau_stuck``) in words, for logs and verdicts."""
    return (
        f"reconstruction {plateau['reconstruction']:.1f} against "
        f"{plateau['half_way_reconstruction']:.1f} at epoch {plateau['half_way_epoch']}, a fall "
        f"of {1 - plateau['ratio']:.0%} (needed {plateau['drop']:.0%})"
    )


def judge_record(judged: dict) -> Verdict:
    """The verdict on a verdict-set or ``dlgpd judge`` record (``training.validate``'s keys);
    the reward is judged when the record has the rewards' spread (``reward_std``)."""
    decision, aliasing = judged.get("decision_error"), judged.get("reward_aliasing")
    if decision is None:
        aliasing = None  # judged with the decision error only
    rule = RULE if aliasing is not None else DECISION_RULE if decision is not None else REWARD_RULE
    max_latent, max_decision = drift_limits(decision, aliasing)
    return judge(
        judged["latent_rmse"][-1],
        judged["image_mae"][-1],
        judged["horizon"],
        max_latent,
        rule,
        reward_rmse=(judged.get("reward_rmse_open_loop") or [None])[-1],
        reward_std=judged.get("reward_std"),
        decision_error=decision,
        max_decision=max_decision,
        reward_aliasing=aliasing,
    )


def judge(
    latent: float,
    image: float,
    horizon: int,
    max_latent: float = MAX_LATENT_RMSE,
    rule: str = RULE,
    reward_rmse: float | None = None,
    reward_std: float | None = None,
    decision_error: float | None = None,
    max_decision: float = MAX_DECISION_ERROR,
    reward_aliasing: float | None = None,
) -> Verdict:
    """The verdict on one set's open-loop numbers at ``horizon``: with ``decision_error``, it
    judges the planner's decisions (and with ``reward_aliasing`` the code's aliases); else the
    reward's drift when both ``reward_rmse`` and the judged rewards' ``reward_std`` are given
    (the rule of 2026-12-17..21)."""
    latent, image = float(latent), float(image)
    reasons = []
    if reward_aliasing is not None:
        reward_aliasing = float(reward_aliasing)
        if not reward_aliasing <= MAX_REWARD_ALIASING:
            reasons.append(
                f"the latent code aliases states of very different reward "
                f"({reward_aliasing:.3%} > {MAX_REWARD_ALIASING:.2%} of latent-neighbour pairs "
                f"have recorded rewards more than {ALIAS_GAP} reward spreads apart: one code "
                "for, e.g., a hanging and a nearly upright pole): the planner cannot tell them "
                "apart; retrain (another --seed)"
            )
    reward = None
    if reward_rmse is not None and reward_std is not None:
        reward = float(reward_rmse) / max(float(reward_std), 1e-9)
    if decision_error is not None:
        decision_error = float(decision_error)
        if not decision_error <= max_decision:
            reasons.append(
                f"the model misjudges the planner's choices (decision error "
                f"{decision_error:.3f} > {max_decision}: its predicted return differences "
                f"between recorded {horizon}-step action sequences from similar observations "
                f"are off by more than {max_decision} x their true spread): the planner would "
                "pick by rewards the model invents; retrain"
            )
    elif reward is not None:
        if not reward <= MAX_REWARD_RMSE:
            reasons.append(
                f"the predicted reward drifts (open-loop RMSE {float(reward_rmse):.3f}, "
                f"{reward:.2f} x the rewards' spread > {MAX_REWARD_RMSE} after {horizon} "
                "steps): the planner would chase rewards the model invents; retrain"
            )
    if not latent <= max_latent:  # NaN fails too
        reasons.append(
            f"the latent prediction drifts (RMSE {latent:.3f} > {max_latent} after "
            f"{horizon} steps): retrain (another --seed, more epochs or data)"
        )
    if not image <= MAX_IMAGE_MAE:
        reasons.append(
            f"predicted images are off (MAE {image:.4f} > {MAX_IMAGE_MAE}): the decoder or "
            "the dynamics did not converge"
        )
    return Verdict(
        not reasons,
        tuple(reasons),
        latent,
        image,
        int(horizon),
        rule,
        max_latent,
        reward,
        decision_error,
        reward_aliasing,
        max_decision,
    )


def recorded_verdict(record: dict) -> Verdict | None:
    """The verdict of a model's ``model.json`` record: its latest ``dlgpd judge`` judgement
    when it has one, else recomputed from its training validation (so models trained before
    verdicts existed get one too); None without either."""
    judgements = record.get("judgements")
    if judgements:
        return judge_record(judgements[-1])
    validation = record.get("validation")
    return verdict(validation) if validation else None


def unfit_warning(record: dict, model: str) -> str | None:
    """The warning ``dlgpd control`` and ``evaluate`` print for a model judged unfit. None
    for a d2e model: the verdict's limits were set on DLGPD models (their latents, their
    decision rule), and a D2E model's validation, though kept under the same keys, is in its
    own latent units (the D2E world model that controls 9/9 has h10 1.09, over every limit)."""
    if record.get("family") == "d2e":
        return None
    judged = recorded_verdict(record)
    if judged is None:
        return f"WARNING: model {model} has no held-out validation; its fitness is unknown"
    if judged.fit:
        return None
    return f"WARNING: model {model} was judged {judged.summary()}"
