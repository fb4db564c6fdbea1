"""The fitness verdict separates the models of issue 15 by their open-loop validation."""

import json
from pathlib import Path

import pytest
from gp_dynamics.fitness import (
    ALIAS_MAX_DECISION_ERROR,
    ALIAS_MAX_LATENT_RMSE,
    DECISION_RULE,
    LEGACY_MAX_LATENT_RMSE,
    MAX_DECISION_ERROR,
    MAX_IMAGE_MAE,
    MAX_LATENT_RMSE,
    MAX_REWARD_ALIASING,
    MAX_REWARD_RMSE,
    REWARD_RULE,
    RULE,
    margin,
    recorded_verdict,
    unfit_warning,
    verdict,
)

REPO = Path(__file__).resolve().parents[3]


def _curve(last):
    return [0.01] * 9 + [last]


def _validation(latent_h10, image_h10, held_out=(0.05, 0.005)):
    """A training record: held-out numbers plus the verdict set's."""
    return {
        "horizon": 10,
        "latent_rmse": _curve(held_out[0]),
        "image_mae": _curve(held_out[1]),
        "verdict_set": {
            "horizon": 10,
            "episodes": 150,
            "held_out": 10,
            "latent_rmse": _curve(latent_h10),
            "image_mae": _curve(image_h10),
        },
    }


@pytest.mark.parametrize(
    ("latent", "image", "fit"),
    [  # verdict-set numbers of fitness.py's table (own training bag, 150 episodes)
        (0.123, 0.0137, True),  # the shipped model: 9/9 swing-ups
        (0.235, 0.0194, True),  # train_s31 seed 0: 8/9
        (0.209, 0.0208, False),  # train_s32 seed 0: 7/9, its images just off
        (0.415, 0.0312, False),  # the best of the 0/9 runs
        (0.532, 0.0197, False),  # --initial-std on train_s31: held-out alone said 0.163, fit
        (0.15, 0.03, False),  # images off alone is enough
        (float("nan"), 0.01, False),  # a diverged run is never fit
    ],
)
def test_verdict_on_the_issues_models(latent, image, fit):
    v = verdict(_validation(latent, image))
    assert v.fit is fit
    assert bool(v.reasons) is (not fit)
    assert ("NOT FIT" in v.summary()) is (not fit)
    assert v.max_latent_rmse == MAX_LATENT_RMSE


def test_the_verdict_set_rules_not_the_few_held_out_episodes():
    v = verdict(_validation(0.532, 0.0197, held_out=(0.163, 0.0142)))
    assert not v.fit and v.latent_rmse == 0.532


def test_an_older_record_is_judged_on_its_held_out_episodes_by_the_old_limit():
    old = {"horizon": 10, "latent_rmse": _curve(0.25), "image_mae": _curve(0.01)}
    v = verdict(old)
    assert not v.fit and v.max_latent_rmse == LEGACY_MAX_LATENT_RMSE
    assert "dlgpd judge" in v.rule


def test_no_validation_is_unfit_and_says_why():
    v = verdict({})
    assert not v.fit and "no held-out validation" in v.reasons[0]


def test_the_warning_is_for_dlgpd_models_only():
    bad = {"validation": {"horizon": 10, "latent_rmse": _curve(1.09), "image_mae": _curve(0.04)}}
    assert "was judged NOT FIT" in unfit_warning(bad, "m")
    assert unfit_warning({"validation": _validation(0.1, 0.01)}, "m") is None
    assert "no held-out validation" in unfit_warning({}, "m")
    assert unfit_warning(bad | {"family": "d2e"}, "m") is None  # DLGPD's limits do not apply


def test_the_newest_judgement_is_the_models_verdict():
    record = {"validation": _validation(0.1, 0.01)}
    assert recorded_verdict(record).fit
    bad = {"horizon": 10, "latent_rmse": _curve(0.5), "image_mae": _curve(0.01)}
    good = {"horizon": 10, "latent_rmse": _curve(0.1), "image_mae": _curve(0.01)}
    assert not recorded_verdict(record | {"judgements": [good, bad]}).fit
    assert recorded_verdict(record | {"judgements": [bad, good]}).fit


def test_shipped_model_is_judged_fit_from_its_record():
    record = json.loads((REPO / "models" / "pendulum" / "model.json").read_text())
    v = recorded_verdict(record)
    assert v is not None and v.fit and v.latent_rmse < MAX_LATENT_RMSE
    assert record["judgements"], "the shipped model carries a judgement on unseen data"


def test_the_verdict_set_is_the_held_out_episodes_then_training_ones_outside_the_evidence():
    import torch
    from gp_dynamics.training import TrainConfig, verdict_order

    order = torch.randperm(500, generator=torch.Generator().manual_seed(0))
    picked = verdict_order(order, 10, TrainConfig())
    assert len(picked) == 150 and picked[:10].tolist() == order[:10].tolist()
    evidence = set(order[10:60].tolist())  # validate's GP evidence: the first 50 training ones
    assert not evidence & set(picked.tolist())
    assert picked[10:].tolist() == order[60:200].tolist()
    assert verdict_order(order[:40], 10, TrainConfig()).tolist() == order[:10].tolist()
    assert len(verdict_order(order, 0, TrainConfig())) == 0


@pytest.mark.parametrize(
    ("latent", "image", "reward", "fit"),
    [  # verdict-set numbers of issue 15's study (reward RMSE at h10; rewards' spread 4.1)
        (0.103, 0.0098, 0.44, True),  # train_s81 seed 0: 8/9
        (0.245, 0.0147, 2.09, False),  # train_s81 seed 1: 6/9, its reward GP drifts
        (0.702, 0.0356, 4.90, False),  # train_s82 seed 0: 0/9
        # the position-and-difference runs (--frame-code 2), given in the same spread of 4.1
        (0.087, 0.0081, 0.071 * 4.1, True),  # train_s91 seed 4: 8/9
        (0.128, 0.0112, 0.251 * 4.1, False),  # train_s91 seed 1: 2/9
        (0.130, 0.0109, 0.245 * 4.1, False),  # train_s91 seed 3: 0/9 (fit by the old 0.25)
    ],
)
def test_a_drifting_reward_prediction_makes_a_model_unfit(latent, image, reward, fit):
    validation = _validation(latent, image)
    judged = validation["verdict_set"]
    judged["reward_rmse_open_loop"] = _curve(reward)
    v = verdict(validation)  # a record without the rewards' spread: the reward is not judged
    assert v.reward_rmse is None and v.fit is (latent <= 0.3 and image <= 0.02)
    judged["reward_std"] = 4.1
    v = verdict(validation)
    assert v.reward_rmse == pytest.approx(reward / 4.1) and v.fit is fit
    assert fit is (latent <= 0.3 and image <= 0.02 and reward / 4.1 <= MAX_REWARD_RMSE)
    assert ("the predicted reward drifts" in " ".join(v.reasons)) is (
        reward / 4.1 > MAX_REWARD_RMSE
    )
    assert "reward spreads" in v.summary()
    # a judgement with the spread judges the reward as well
    assert recorded_verdict({"judgements": [judged]}).fit is v.fit


def test_the_margin_ranks_by_the_reward_when_it_is_known():
    # train_s81 seed 1 (6/9) beats train_s82 seed 0 (0/9) by latent and image alone; its
    # drifting reward only counts when given
    assert margin(0.245, 0.0147) == pytest.approx(0.245 / MAX_LATENT_RMSE)
    assert margin(0.245, 0.0147, 0.51) == pytest.approx(0.51 / MAX_REWARD_RMSE)
    fit = margin(0.103, 0.0098, 0.107)  # train_s81 seed 0, 8/9: its reward is its worst number
    assert fit == pytest.approx(0.107 / MAX_REWARD_RMSE) and fit > 0.0098 / MAX_IMAGE_MAE
    assert fit < 1
    assert margin(0.245, 0.0147, 0.51) > margin(0.245, 0.0147) > margin(0.103, 0.0098, 0.107)


@pytest.mark.parametrize(
    ("latent", "image", "reward", "decision", "fit"),
    [  # verdict sets rebuilt by `dlgpd judge --verdict-set` (rewards' spread 4.1)
        (0.062, 0.0070, 0.333, 0.138, True),  # train_s94 seed 2: 9/9
        (0.173, 0.0121, 0.522, 0.199, True),  # train_s95 seed 1: 9/9, a figure-eight code
        (0.235, 0.0128, 1.094, 0.466, True),  # train_s95 seed 2: 9/9, drifts 0.266 spreads
        (0.128, 0.0112, 1.045, 0.534, False),  # train_s91 seed 1: 2/9
        (0.155, 0.0106, 1.187, 0.672, False),  # train_s91 seed 3 (re-trained): 6/9
        (0.350, 0.0100, 0.300, 0.200, False),  # the latent limit still applies
    ],
)
def test_the_decision_error_replaces_the_reward_drift_when_known(
    latent, image, reward, decision, fit
):
    validation = _validation(latent, image)
    judged = validation["verdict_set"]
    judged |= {"reward_rmse_open_loop": _curve(reward), "reward_std": 4.1}
    old = verdict(validation)  # a record from before the decision error: the reward rules
    assert old.rule == REWARD_RULE and old.decision_error is None
    assert old.fit is (latent <= 0.3 and reward / 4.1 <= MAX_REWARD_RMSE)
    judged["decision_error"] = decision
    v = verdict(validation)  # a record from before the reward aliasing: the decision rule
    assert (
        v.rule == DECISION_RULE
        and v.reward_aliasing is None
        and v.decision_error == pytest.approx(decision)
        and v.fit is fit
    )
    assert fit is (latent <= MAX_LATENT_RMSE and decision <= MAX_DECISION_ERROR)
    assert ("misjudges the planner's choices" in " ".join(v.reasons)) is (
        decision > MAX_DECISION_ERROR
    )
    assert "the predicted reward drifts" not in " ".join(v.reasons)
    assert "(not judged)" in v.summary() and "decision error h10" in v.summary()
    assert recorded_verdict({"judgements": [judged]}).fit is fit


def test_the_margin_ranks_by_the_decision_error_over_the_reward():
    # train_s95 seed 2 (9/9) drifts more than train_s91 seed 1 (2/9) but decides better
    good, bad = margin(0.235, 0.0128, 0.266, 0.466), margin(0.128, 0.0112, 0.251, 0.534)
    assert good == pytest.approx(0.466 / MAX_DECISION_ERROR) and good < 1 < bad
    assert margin(0.5, 0.01, 0.1, 0.1) == pytest.approx(0.5 / MAX_LATENT_RMSE)


def test_the_decision_error_sees_rewards_that_do_not_belong_to_the_actions(evidence_bags):
    """The shipped model, GPs on 4 recorded episodes, judging the other 4: the recorded
    rewards give a small error, the same rewards shifted to another episode a large one; the
    episodes' order does not matter."""
    import dataclasses

    import torch
    from gp_dynamics.data import load_rollouts
    from gp_dynamics.evidence import build_evidence
    from gp_dynamics.model import Dynamics, load_model
    from gp_dynamics.training import decision_error

    model = load_model(REPO / "models" / "pendulum").model
    rollouts = load_rollouts([evidence_bags["standard"]], model.network.resolution)
    evidence, judged = rollouts.subset([0, 1, 2, 3]), rollouts.subset([4, 5, 6, 7])
    dynamics = Dynamics(model, build_evidence(model, evidence), dtype=torch.float64)

    def encoded(rollouts):
        obs = rollouts.observations(slice(None))
        return model.encode_mean(obs.flatten(0, 1)).reshape(*obs.shape[:2], -1)

    right = decision_error(dynamics, judged, encoded(judged), 10)
    assert right["decision_segments"] == 4 * (28 + 1 - 10)
    assert right["decision_pairs"] == 5 * right["decision_segments"]
    wrong = dataclasses.replace(judged, rewards=judged.rewards.roll(1, 0))
    assert (
        decision_error(dynamics, wrong, encoded(wrong), 10)["decision_error"]
        > 2 * right["decision_error"]
    )
    reordered = judged.subset([2, 0, 3, 1])
    shuffled = decision_error(dynamics, reordered, encoded(reordered), 10)
    assert shuffled["decision_error"] == pytest.approx(right["decision_error"], rel=1e-9)


@pytest.mark.parametrize(
    ("latent", "image", "decision", "aliasing", "fit"),
    [  # verdict sets rebuilt by `dlgpd judge --verdict-set` (2026-12-22; shipped: --bags)
        (0.080, 0.0078, 0.134, 0.0, True),  # the shipped model on bags/pendulum_evidence
        (0.411, 0.0172, 0.542, 0.0, True),  # train_s95 seed 3: 9/9 (NOT FIT by the decision rule)
        (0.128, 0.0112, 0.534, 0.00143, False),  # train_s91 seed 1: 2/9, hanging = upright
        (0.155, 0.0106, 0.672, 0.0, False),  # train_s91 seed 3 (its aliasing not measured): 6/9
        (0.500, 0.0100, 0.200, 0.0, False),  # a drift past the looser limit still fails
        (0.100, 0.0300, 0.200, 0.0, False),  # images off alone is enough
    ],
)
def test_the_reward_aliasing_rules_with_looser_drift_limits_when_known(
    latent, image, decision, aliasing, fit
):
    validation = _validation(latent, image)
    judged = validation["verdict_set"]
    judged |= {"decision_error": decision, "reward_aliasing": aliasing}
    v = verdict(validation)
    assert v.rule == RULE and v.reward_aliasing == pytest.approx(aliasing) and v.fit is fit
    assert v.max_latent_rmse == ALIAS_MAX_LATENT_RMSE
    assert v.max_decision_error == ALIAS_MAX_DECISION_ERROR
    assert fit is (
        latent <= ALIAS_MAX_LATENT_RMSE
        and image <= MAX_IMAGE_MAE
        and decision <= ALIAS_MAX_DECISION_ERROR
        and aliasing <= MAX_REWARD_ALIASING
    )
    assert ("aliases states of very different reward" in " ".join(v.reasons)) is (
        aliasing > MAX_REWARD_ALIASING
    )
    assert "reward aliasing" in v.summary()
    assert recorded_verdict({"judgements": [judged]}).fit is fit
    ranked = margin(latent, image, None, decision, aliasing)
    assert (ranked <= 1) is fit


def test_reward_aliasing_counts_pairs_of_one_code_with_far_apart_rewards():
    """Synthetic: 20 episodes of 10 steps; a code that keeps the two reward levels apart has no
    aliases, one that maps half of the low-reward states onto the high ones has many."""
    import torch
    from gp_dynamics.data import Rollouts
    from gp_dynamics.fitness import ALIAS_NEIGHBOURS
    from gp_dynamics.training import reward_aliasing

    e, t = 20, 10
    g = torch.Generator().manual_seed(0)
    low = torch.arange(e) % 2 == 0  # even episodes hang (reward -9), odd ones are up (-0.1)
    rewards = torch.where(low[:, None], -9.0, -0.1).expand(e, t).clone()
    code = torch.where(low[:, None], 3.0, 0.0).expand(e, t + 1).clone()
    truth = torch.stack([code, torch.rand(e, t + 1, generator=g)], -1)
    rollouts = Rollouts(
        torch.zeros(e, t + 2, 3, 2, 2),
        torch.zeros(e, t, 1),
        rewards,
        torch.zeros(e, t + 2, 2),
        ["standard"] * e,
        [],
    )
    apart = reward_aliasing(rollouts, truth)
    assert apart["reward_aliasing"] == 0.0 and apart["alias_pairs"] == e * t * ALIAS_NEIGHBOURS
    crossed = truth.clone()
    crossed[::4, :, 0] = 0.0  # every other hanging episode gets the upright code
    aliased = reward_aliasing(rollouts, crossed)
    assert aliased["reward_aliasing"] > 0.1 and aliased["alias_gap_max"] > 1.5


def test_recorded_rewards_have_few_aliases_under_the_shipped_model_and_shifted_ones_many(
    evidence_bags,
):
    """The shipped model's codes of 8 recorded episodes: few pairs alias their own rewards
    (8 episodes are sparse: some nearest codes of other episodes are other states; the verdict
    judges 150), many alias the same rewards moved to other episodes."""
    import dataclasses

    from gp_dynamics.data import load_rollouts
    from gp_dynamics.model import load_model
    from gp_dynamics.training import reward_aliasing

    model = load_model(REPO / "models" / "pendulum").model
    rollouts = load_rollouts([evidence_bags["standard"]], model.network.resolution)
    obs = rollouts.observations(slice(None))
    truth = model.encode_mean(obs.flatten(0, 1)).reshape(*obs.shape[:2], -1).detach()
    own = reward_aliasing(rollouts, truth)
    moved = dataclasses.replace(rollouts, rewards=rollouts.rewards.roll(1, 0))
    assert own["reward_aliasing"] < 0.05
    assert reward_aliasing(moved, truth)["reward_aliasing"] > 5 * own["reward_aliasing"]
