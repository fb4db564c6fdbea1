"""Is a trained model fit for control? A verdict from held-out data alone (no simulator).

``dlgpd train`` holds out whole episodes and rolls the transition GPs' mean forward open loop
from three encoded observations of each (its first step, the last that leaves a full horizon,
and between) with the recorded actions (``training.validate``). A model whose latent
prediction drifts within a planning-relevant horizon misleads the planner whatever the
optimiser: the bad retrained models of issue 15 drifted to a normalised latent RMSE of 0.446
(first steps only) and 0.314 (three starts; 0/9 swing-ups) at 10 steps, where models that
control (shipped: 0.061 first steps, 0.075 three starts; the seed-1 retrain that the paper's
CEM swings up: 0.087) stay below 0.1. The rule uses only images, actions and rewards of
held-out episodes, so it applies to a real robot's recordings as well.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

# Thresholds (normalised latent units, pixel intensity in [0, 1]) at the validation horizon.
MAX_LATENT_RMSE = 0.2
MAX_IMAGE_MAE = 0.02
RULE = (
    f"open-loop prediction of held-out episodes at the validation horizon: normalised latent "
    f"RMSE <= {MAX_LATENT_RMSE} and decoded-image MAE <= {MAX_IMAGE_MAE}"
)


def margin(latent_rmse: float, image_mae: float) -> float:
    """The verdict's worst normalised number: the larger of each over its limit (<= 1: fit;
    lower is better). Checkpoint selection, candidates and ``--retries`` rank by it."""
    return max(latent_rmse / MAX_LATENT_RMSE, image_mae / MAX_IMAGE_MAE)


# A fit verdict is necessary, not sufficient: two retrains it judged fit (issue 15's
# --initial-std runs) swung up 0/9 and 3/9, the first one failing with the paper's CEM too.
FIT_CAVEAT = (
    "held-out prediction is good, which control needs but which does not promise it (2 of the "
    "13 retrains evaluated so far were judged fit and failed): evaluate before relying on the model"
)


@dataclass(frozen=True)
class Verdict:
    fit: bool
    reasons: tuple[str, ...]  # why not (empty when fit)
    latent_rmse: float
    image_mae: float
    horizon: int
    rule: str = RULE

    def as_dict(self) -> dict:
        return asdict(self) | {"reasons": list(self.reasons)}

    def summary(self) -> str:
        head = "FIT for control" if self.fit else "NOT FIT for control"
        numbers = (
            f"latent RMSE h{self.horizon} {self.latent_rmse:.3f} (max {MAX_LATENT_RMSE}), "
            f"image MAE h{self.horizon} {self.image_mae:.4f} (max {MAX_IMAGE_MAE})"
        )
        if self.fit:
            return f"{head}: {numbers}; {FIT_CAVEAT}"
        return f"{head}: {numbers}; {'; '.join(self.reasons)}"


def verdict(validation: dict) -> Verdict:
    """The verdict on ``training.validate``'s record; unfit when the record is missing."""
    if not validation or not validation.get("latent_rmse"):
        return Verdict(
            False,
            ("no held-out validation (too few episodes to hold any out)",),
            float("nan"),
            float("nan"),
            0,
        )
    latent = float(validation["latent_rmse"][-1])
    image = float(validation["image_mae"][-1])
    reasons = []
    if not latent <= MAX_LATENT_RMSE:  # NaN fails too
        reasons.append(
            f"the latent prediction drifts (RMSE {latent:.3f} > {MAX_LATENT_RMSE} after "
            f"{validation['horizon']} steps): retrain (another --seed, more epochs or data)"
        )
    if not image <= MAX_IMAGE_MAE:
        reasons.append(
            f"predicted images are off (MAE {image:.4f} > {MAX_IMAGE_MAE}): the decoder or "
            "the dynamics did not converge"
        )
    return Verdict(not reasons, tuple(reasons), latent, image, int(validation["horizon"]))


def recorded_verdict(record: dict) -> Verdict | None:
    """The verdict stored in a model's ``model.json`` record, recomputed from its validation
    (so models trained before verdicts existed get one too); None without validation."""
    validation = record.get("validation")
    return verdict(validation) if validation else None


def unfit_warning(record: dict, model: str) -> str | None:
    """The warning ``dlgpd control`` and ``evaluate`` print for a model judged unfit."""
    judged = recorded_verdict(record)
    if judged is None:
        return f"WARNING: model {model} has no held-out validation; its fitness is unknown"
    if judged.fit:
        return None
    return f"WARNING: model {model} was judged {judged.summary()}"
