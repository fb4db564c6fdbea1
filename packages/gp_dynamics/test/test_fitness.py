"""The fitness verdict separates the models of issue 15 by their held-out validation."""

import json
from pathlib import Path

import pytest
from gp_dynamics.fitness import MAX_LATENT_RMSE, recorded_verdict, verdict

REPO = Path(__file__).resolve().parents[3]


def _validation(latent_h10, image_h10):
    return {
        "horizon": 10,
        "latent_rmse": [0.01] * 9 + [latent_h10],
        "image_mae": [0.005] * 9 + [image_h10],
    }


@pytest.mark.parametrize(
    ("latent", "image", "fit"),
    [
        (0.061, 0.010, True),  # the shipped model: 9/9 swing-ups
        (0.087, 0.010, True),  # retrained seed 1: the paper CEM swings it up
        (0.446, 0.026, False),  # retrained seed 0: fails even with the paper CEM
        (0.15, 0.03, False),  # images off alone is enough
        (float("nan"), 0.01, False),  # a diverged run is never fit
    ],
)
def test_verdict_on_the_issues_models(latent, image, fit):
    v = verdict(_validation(latent, image))
    assert v.fit is fit
    assert bool(v.reasons) is (not fit)
    assert ("NOT FIT" in v.summary()) is (not fit)


def test_no_validation_is_unfit_and_says_why():
    v = verdict({})
    assert not v.fit and "no held-out validation" in v.reasons[0]


def test_shipped_model_is_judged_fit_from_its_record():
    record = json.loads((REPO / "models" / "pendulum" / "model.json").read_text())
    v = recorded_verdict(record)
    assert v is not None and v.fit and v.latent_rmse < MAX_LATENT_RMSE
