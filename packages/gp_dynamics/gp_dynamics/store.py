"""The evidence store behind the gp_dynamics node (no ROS): validate, build, switch atomically.

A swap request is validated (paths inside the bag root, readable bags with the required topics,
complete episodes of the same task), encoded and factorised off to the side; only a finished
version replaces the current one, by a single reference assignment. Any failure raises
`SwapError` with the reason, and the current version stays in force.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from gp_dynamics.data import Rollouts, load_rollouts, select_rollouts, unfinished_note
from gp_dynamics.evidence import (
    Evidence,
    _digest,
    build_evidence,
    grown,
    live_evidence,
    load_evidence,
    save_evidence,
    without_rewards,
)
from gp_dynamics.labelled import LabelledMean
from gp_dynamics.live import LiveEpisode
from gp_dynamics.model import POSTERIORS, DLGPDModel, LoadedModel, mean_snapshots
from gp_dynamics.posterior import FusedMean, MeanSnapshot
from gp_dynamics.refit import (
    REFIT_POINTS,
    RefitInfo,
    hyperparameters_id,
    load_hyperparameters,
    refit,
    save_hyperparameters,
)
from gp_dynamics.success import (
    CURVATURE,
    SuccessModel,
    fit_success,
    labelled_latents,
    load_success_record,
)
from gp_dynamics.value import ValueConfig, ValueFunction, evidence_value

WHICH = ("both", "transition", "reward")
REWARDS = ("dense", "labels")
SUCCESS_FILE = "success.json"  # the success model `dlgpd train-reward` adds to a model folder


MAX_BAGS = 64  # bag paths per request
MAX_PATH_CHARS = 1024  # per bag path (Linux allows 4096 bytes in all, 255 per component)
MAX_COMPONENT_CHARS = 255
MAX_REFIT_STEPS = 1000  # per request: a refit step costs up to ~1.2 s (50 rollouts, all points)


class SwapError(RuntimeError):
    """A swap request that cannot be served; the message says why."""


def _short(raw: str, limit: int = 80) -> str:
    """A path for an error message: repr, cut to ``limit`` characters."""
    text = repr(raw)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(raw)} characters)"


def _check_path_text(raw) -> None:
    """Refuse paths no bag can have, before touching the file system."""
    if not isinstance(raw, str):
        raise SwapError(f"bag paths must be strings, got {type(raw).__name__}")
    if not raw or not raw.strip():
        raise SwapError("an empty bag path was given")
    if len(raw) > MAX_PATH_CHARS:
        raise SwapError(f"bag path of {len(raw)} characters (at most {MAX_PATH_CHARS})")
    if any(ord(c) < 32 or ord(c) == 127 for c in raw):
        raise SwapError(f"bag path {_short(raw)} contains control characters (NUL, newline...)")
    if any(len(part) > MAX_COMPONENT_CHARS for part in raw.split("/")):
        raise SwapError(f"bag path {_short(raw)} has a name longer than {MAX_COMPONENT_CHARS}")


@dataclass(frozen=True)
class GPDynamicsConfig:
    """gp_dynamics node parameters."""

    model: str = "models/pendulum"
    bag_root: str = "bags"
    evidence: tuple[str, ...] = ("pendulum_evidence",)
    max_rollouts: int = 50
    evidence_seed: int = -1
    task: str = "pendulum"
    posterior: str = "sparse"
    inducing_points: int = 384
    threads: int = 1
    heartbeat_period: float = 0.5
    state_file: str = ""
    max_evidence_transitions: int = 5600
    grow_live: bool = False
    reward: str = "dense"
    success_model: str = ""
    value_gamma: float = ValueConfig.gamma  # README, "Terminal value"
    refit_steps: int = 0
    refit_points: int = REFIT_POINTS

    def __post_init__(self) -> None:
        if not self.evidence:
            raise ValueError("evidence must name at least one bag (relative to bag_root)")
        if self.max_rollouts < 0:
            raise ValueError(f"max_rollouts must be >= 0 (0 = all), got {self.max_rollouts}")
        if self.posterior not in POSTERIORS:
            raise ValueError(f"posterior must be one of {POSTERIORS}, got {self.posterior!r}")
        if self.inducing_points < 1:
            raise ValueError(f"inducing_points must be >= 1, got {self.inducing_points}")
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")
        if self.max_evidence_transitions < 0:
            raise ValueError(
                f"max_evidence_transitions must be >= 0 (0 = no limit), got "
                f"{self.max_evidence_transitions}"
            )
        if not self.heartbeat_period > 0:
            raise ValueError(f"heartbeat_period must be > 0 s, got {self.heartbeat_period}")
        if not 0 <= self.value_gamma < 1:
            raise ValueError(
                f"value_gamma must be in [0, 1) (0 = no value), got {self.value_gamma}"
            )
        if self.refit_steps < 0:
            raise ValueError(f"refit_steps must be >= 0 (0 = none), got {self.refit_steps}")
        if self.refit_points < 0:
            raise ValueError(f"refit_points must be >= 0 (0 = all), got {self.refit_points}")
        if self.reward not in REWARDS:
            raise ValueError(f"reward must be one of {REWARDS}, got {self.reward!r}")

    @property
    def labels(self) -> bool:
        return self.reward == "labels"

    @property
    def success_path(self) -> Path:
        return Path(self.success_model) if self.success_model else Path(self.model) / SUCCESS_FILE


DESCRIPTIONS = {
    "model": "model folder (model.json + model.safetensors)",
    "bag_root": "directory that every evidence bag path is relative to (and must stay inside)",
    "evidence": "evidence bags at start, relative to bag_root",
    "max_rollouts": "evidence rollouts at start (0 = all complete episodes)",
    "evidence_seed": "draw the start evidence at random with this seed (-1 = the first ones)",
    "task": "task every evidence episode must belong to",
    "posterior": f"one of {POSTERIORS}: how the planner evaluates the GP means",
    "inducing_points": "at most this many inducing points per GP for the sparse posterior (fewer "
    "when the tolerance is met earlier)",
    "threads": "torch threads for building evidence (keep the planner's cores free)",
    "heartbeat_period": "seconds between republications of ~/evidence (planners treat a "
    "silent gp_dynamics as gone)",
    "state_file": "JSON file that remembers the last successful swap, so a restarted node "
    "comes back with it ('' = start from the parameters every time)",
    "grow_live": "append every episode the graph completes to the evidence as soon as it is "
    "complete (else only on a SwapEvidence request with mode 'append' and no bag paths)",
    "reward": f"one of {REWARDS}: dense (the reward GP on the recorded rewards) or labels (SOLAR: "
    "planners score states with the success model learned from sparse labels; no recorded "
    "reward is read, the reward GP is not conditioned, and a SwapEvidence with model 'reward' "
    "refits the success model to the bags' labels)",
    "value_gamma": "discount of the terminal value fitted on every evidence version and "
    "published with its snapshot (value iteration on the GP means over the evidence states, a "
    "few seconds per swap; planners add it at each plan's final state); 0 = none",
    "success_model": "reward labels: the success.json to start from ('' = the model folder's "
    "success.json, written by `dlgpd train-reward` or `dlgpd improve`)",
    "refit_steps": "Adam steps on the GPs' hyperparameters (marginal likelihood of the evidence, "
    "from the trained values) before the start evidence goes out; 0 = the trained ones. A "
    "SwapEvidence request asks for its own (refit_steps)",
    "refit_points": "transitions a refit fits the likelihood on, drawn at random (seed 0; the "
    "cost grows as the cube); 0 = all of them",
    "max_evidence_transitions": "growth (SwapEvidence mode 'append') keeps at most this many "
    "transitions per GP, dropping the oldest first (the start or swapped evidence before any "
    "appended episode); 0 = no limit. 5600 = 200 rollouts, the largest evidence in make bench",
}


@dataclass(frozen=True)
class EvidenceVersion:
    """One installed evidence version and the snapshots planners evaluate."""

    evidence: Evidence
    transition: MeanSnapshot
    reward: MeanSnapshot
    bag_paths: tuple[str, ...]
    max_rollouts: int
    seconds: float
    installed: float
    grown: bool = False  # holds live episodes (restored from the state file's evidence copy)
    success: SuccessModel | None = None  # reward labels: what planners score states with
    success_bags: tuple[str, ...] = ()  # the labelled bags it was fitted to (() = the file's)
    value: ValueFunction | None = None  # terminal value for the planners (value_gamma > 0)
    note: str = ""  # what the user should know about the bags it came from (unfinished files)
    model: DLGPDModel | None = None  # refitted GP hyperparameters (None = the trained ones)
    refit: RefitInfo | None = None  # what the refit that made ``model`` did (None: restored)
    refit_steps: int = 0  # the steps of that refit (0 = the trained hyperparameters)

    @functools.cached_property  # the heartbeat asks for the id twice a second
    def hyper_id(self) -> str:
        """The refitted hyperparameters' digest ("" = the trained ones)."""
        return "" if self.model is None else hyperparameters_id(self.model)

    @property
    def evidence_id(self) -> str:
        """The evidence's id; combined with the success model's under reward labels (a reward
        swap, new success model and same transitions, is a new version too) and with refitted
        hyperparameters' (the same evidence refitted is another version)."""
        text = self.evidence.evidence_id
        if self.success is not None:
            text += json.dumps(self.success.to_dict(), sort_keys=True)
        if self.model is not None:
            text += "refit" + self.hyper_id
        if text == self.evidence.evidence_id:
            return text
        return hashlib.sha256(text.encode()).hexdigest()[:12]


class EvidenceStore:
    def __init__(self, loaded: LoadedModel, config: GPDynamicsConfig) -> None:
        self.loaded, self.config = loaded, config
        self.bag_root = Path(config.bag_root).resolve()
        self._current: EvidenceVersion | None = None
        self._swap_lock = threading.Lock()  # one swap at a time
        self.state_error = ""  # why the last version could not be remembered in state_file
        self.success_record: dict = {}  # reward labels: the start success.json (its settings)
        self._start_success: SuccessModel | None = None
        self._start_bags: tuple[str, ...] = ()  # labelled bags of _start_success (() = file)
        if config.labels:
            self._start_success, self.success_record = load_success_record(
                config.success_path, loaded.checkpoint_id
            )

    @property
    def current(self) -> EvidenceVersion | None:
        return self._current

    # -- validation -------------------------------------------------------------------------
    def resolve(self, bag_paths: list[str] | tuple[str, ...]) -> list[Path]:
        if not bag_paths:
            raise SwapError("no bag paths given")
        if len(bag_paths) > MAX_BAGS:
            raise SwapError(f"at most {MAX_BAGS} bag paths per request, got {len(bag_paths)}")
        resolved = []
        for raw in bag_paths:
            _check_path_text(raw)
            try:
                path = (self.bag_root / raw).resolve()
            except (OSError, RuntimeError, ValueError) as exc:  # loops, odd file systems
                raise SwapError(f"cannot resolve bag path {_short(raw)}: {exc}") from None
            if not path.is_relative_to(self.bag_root):
                raise SwapError(f"{_short(raw)} is outside the bag root {self.bag_root}")
            try:
                if not path.exists():
                    raise SwapError(f"bag {_short(raw)} does not exist under {self.bag_root}")
                if not path.is_dir() or not any(path.glob("*.mcap")):
                    raise SwapError(f"{_short(raw)} is not a bag directory (no .mcap files)")
            except OSError as exc:  # permissions, names the file system refuses
                raise SwapError(f"cannot read bag {_short(raw)}: {exc.strerror}") from None
            resolved.append(path)
        return resolved

    def _load(self, paths: list[Path], max_rollouts: int, seed: int) -> Rollouts:
        resolution = self.loaded.model.network.resolution
        try:
            pool = load_rollouts(
                paths, resolution, 0 if seed >= 0 else max_rollouts, self.config.task
            )
        except Exception as exc:  # noqa: BLE001 (corrupt bags raise many types; all are refusals)
            raise SwapError(f"cannot use {[p.name for p in paths]}: {exc}") from None
        if pool.episodes == 0:
            raise SwapError(f"no complete episodes in {[p.name for p in paths]}")
        return select_rollouts(pool, max_rollouts, seed)  # subsets keep the pool's unfinished

    # -- building and switching -------------------------------------------------------------
    def prepare(
        self,
        bag_paths: list[str] | tuple[str, ...],
        max_rollouts: int = 0,
        which: str = "both",
        seed: int = -1,
        refit_steps: int = 0,
        hyper: DLGPDModel | None = None,
    ) -> EvidenceVersion:
        """Build (but do not install) a new version; raises SwapError with the reason.
        ``refit_steps`` > 0 refits the GPs' hyperparameters on the new evidence first;
        ``hyper`` conditions with these hyperparameters instead (a restored refit of
        ``refit_steps``)."""
        which = which or "both"
        if which not in WHICH:
            raise SwapError(f"model must be one of {WHICH}, got {_short(which)}")
        labels = self.config.labels
        _check_refit_steps(refit_steps)
        if refit_steps and labels and which == "reward":
            raise SwapError(
                "refit_steps refit the transition GPs on new transitions; a reward-only swap "
                "under reward labels keeps the transitions"
            )
        if which != "both" and self._current is None and not (labels and which == "transition"):
            raise SwapError(f"a {which}-only swap needs evidence in force for the other model")
        started = time.monotonic()
        paths = self.resolve(bag_paths)
        rel = tuple(str(p.relative_to(self.bag_root)) for p in paths)
        current = self._current
        if labels:  # the reward is the success model: "reward" and "both" refit it to the labels
            if which == "transition":  # in these bags; "transition" keeps it
                success, bags = (
                    (current.success, current.success_bags)
                    if current
                    else (self._start_success, self._start_bags)
                )
            else:
                success, bags = self._fit_success(paths), rel
            if which == "reward":  # the transitions stay as they are
                return replace(
                    current,
                    success=success,
                    success_bags=bags,
                    seconds=time.monotonic() - started,
                    installed=time.time(),
                    note="",  # the transitions' bags were read (and noted) before
                )
        rollouts = self._load(paths, max_rollouts, seed)
        model, checkpoint = self.loaded.model, self.loaded.checkpoint_id
        with torch.no_grad():
            new = build_evidence(model, rollouts, checkpoint_id=checkpoint)
            if which != "both" and not labels:
                new = _combine(current.evidence, new, which, checkpoint)
        model, info = (hyper, None) if hyper is not None else self._refitted(new, refit_steps)
        version = self._conditioned(
            new, rel, max_rollouts, started, model=model, refit=info, refit_steps=refit_steps
        )
        if labels:
            version = replace(version, success=success, success_bags=bags)
        return replace(version, note=unfinished_note(rollouts))

    def _fit_success(self, paths: list[Path]) -> SuccessModel:
        """The success model refitted to the labels in ``paths`` (the start file's settings)."""
        from recording.dataset import load_episodes

        record = self.success_record
        try:
            episodes = [e for p in paths for e in load_episodes(p).episodes]
            with torch.no_grad():
                s, a, y = labelled_latents(
                    self.loaded.model, episodes, record.get("unlabelled") == "failed"
                )
            return fit_success(
                s,
                a,
                y,
                l2=float(record.get("l2", 1e-2)),
                curvature=float(record.get("curvature", CURVATURE)),
                free=tuple(int(i) for i in record.get("free_dims", ())),
            )
        except Exception as exc:  # noqa: BLE001 (corrupt bags, no labels, one class only)
            raise SwapError(
                f"cannot fit a success model to the labels of {[p.name for p in paths]}: {exc}"
            ) from None

    def _refitted(
        self, evidence: Evidence, steps: int
    ) -> tuple[DLGPDModel | None, RefitInfo | None]:
        """The model with its GP hyperparameters refitted on ``evidence`` (None, None for 0
        steps); SwapError if the refit fails or ends in non-finite values."""
        if not steps:
            return None, None
        labels = self.config.labels
        try:
            model, info = refit(
                self.loaded.model,
                without_rewards(evidence) if labels else evidence,
                steps,
                points=self.config.refit_points,
                reward=not labels,  # reward labels: the reward GP is not conditioned at all
            )
        except Exception as exc:  # noqa: BLE001 (a failed Cholesky, an optimiser error)
            raise SwapError(
                f"cannot refit the GPs' hyperparameters on this evidence: {exc}"
            ) from None
        if not all(torch.isfinite(p).all() for p in model.parameters()) or not all(
            math.isfinite(v) for v in info.transition_nll
        ):
            raise SwapError(
                f"the refit of {steps} steps ended in non-finite values; not installed"
            )
        return model, info

    def _conditioned(
        self,
        evidence: Evidence,
        bag_paths: tuple[str, ...],
        max_rollouts: int,
        started: float,
        grown: bool = False,
        model: DLGPDModel | None = None,
        refit: RefitInfo | None = None,
        refit_steps: int = 0,
    ) -> EvidenceVersion:
        """The snapshots of ``evidence`` as a version ready to install, conditioned with
        ``model``'s hyperparameters (None: the trained ones; a refit of ``refit_steps``
        otherwise); SwapError if unusable."""
        labels = self.config.labels
        if labels:
            evidence = without_rewards(evidence)  # no recorded reward is kept or used
        with torch.no_grad():
            try:
                transition, reward = mean_snapshots(
                    self.loaded.model if model is None else model,
                    evidence,
                    self.config.posterior,
                    self.config.inducing_points,
                    reward=not labels,
                )
            except Exception as exc:  # noqa: BLE001 (e.g. a factorisation that fails)
                raise SwapError(f"cannot condition the GPs on this evidence: {exc}") from None
        for snap in (transition, reward):
            if not (torch.isfinite(snap.weights).all() and torch.isfinite(snap.points).all()):
                raise SwapError("the evidence gives non-finite GP weights; not installed")
        current = self._current
        success = (current.success if current else self._start_success) if labels else None
        value = None
        if self.config.value_gamma:
            fused = (
                FusedMean(transition, reward)
                if success is None
                else LabelledMean(transition, reward, success)
            )
            try:
                value = evidence_value(fused, evidence, self.config.value_gamma)
            except Exception as exc:  # noqa: BLE001 (non-finite predictions, a failed solve)
                raise SwapError(f"cannot fit the terminal value on this evidence: {exc}") from None
        return EvidenceVersion(
            evidence,
            transition,
            reward,
            bag_paths,
            max_rollouts,
            time.monotonic() - started,
            time.time(),
            grown,
            success=success,
            success_bags=(current.success_bags if current else self._start_bags) if labels else (),
            value=value,
            model=model,
            refit=refit,
            refit_steps=refit_steps if model is not None else 0,
        )

    def prepare_growth(
        self,
        bag_paths: list[str] | tuple[str, ...] = (),
        max_rollouts: int = 0,
        live: list[LiveEpisode] | tuple[LiveEpisode, ...] = (),
        refit_steps: int = 0,
    ) -> tuple[EvidenceVersion, int, int]:
        """The current evidence plus the rollouts of ``bag_paths`` and the ``live`` episodes,
        bounded by ``max_evidence_transitions`` (oldest transitions leave first). Returns the
        version (not installed), the rollouts appended and the transitions evicted. The
        hyperparameters in force stay, unless ``refit_steps`` refit them on the grown evidence
        (from the trained values)."""
        current = self._current
        if current is None:
            raise SwapError("growing needs evidence in force; swap some in first")
        _check_refit_steps(refit_steps)
        started = time.monotonic()
        model, checkpoint = self.loaded.model, self.loaded.checkpoint_id
        parts, rel, note = [], (), ""
        if bag_paths:
            paths = self.resolve(bag_paths)
            rollouts = self._load(paths, max_rollouts, -1)
            note = unfinished_note(rollouts)
            with torch.no_grad():
                parts.append(build_evidence(model, rollouts, checkpoint_id=checkpoint))
            rel = tuple(str(p.relative_to(self.bag_root)) for p in paths)
        for episode in live:
            if episode.task != self.config.task:
                raise SwapError(f"live episode {episode.episode} is of task {episode.task!r}")
            parts.append(live_evidence(episode, checkpoint, model.latent_dim, model.action_dim))
        if not parts:
            raise SwapError(
                "nothing to append: no bag given and no complete episode has been recorded "
                "since the last growth"
            )
        evidence, evicted = grown(
            current.evidence, parts, self.config.max_evidence_transitions, checkpoint
        )
        sources = tuple(dict.fromkeys(current.bag_paths + rel + (("live",) if live else ())))
        model, info = (
            self._refitted(evidence, refit_steps) if refit_steps else (current.model, None)
        )
        version = self._conditioned(
            evidence,
            sources,
            0,
            started,
            grown=True,
            model=model,
            refit=info,
            refit_steps=refit_steps or current.refit_steps,
        )
        return replace(version, note=note), sum(p.rollouts for p in parts), evicted

    def grow(
        self, bag_paths=(), max_rollouts: int = 0, live=(), refit_steps: int = 0
    ) -> tuple[EvidenceVersion, int, int]:
        """Build and install a grown version (see prepare_growth), atomically like a swap."""
        return self._build_and_install(
            lambda: self.prepare_growth(bag_paths, max_rollouts, live, refit_steps),
            "grow the evidence",
        )

    def _build_and_install(self, build, what: str):
        """One build at a time; anything unforeseen while building is a refusal too."""
        if not self._swap_lock.acquire(blocking=False):
            raise SwapError("another swap is being built; try again when it has finished")
        try:
            try:
                result = build()
            except SwapError:
                raise
            except Exception as exc:  # noqa: BLE001
                raise SwapError(f"cannot {what} ({type(exc).__name__}: {exc})") from None
            self.install(result[0] if isinstance(result, tuple) else result)
            return result
        finally:
            self._swap_lock.release()

    def install(self, version: EvidenceVersion) -> None:
        self._current = version  # one reference: readers see the old or the new, never a mix
        if not self.config.state_file:
            return
        try:
            state = {"bag_paths": list(version.bag_paths), "max_rollouts": version.max_rollouts}
            if version.success is not None and version.success_bags:
                state["success_model"] = version.success.to_dict()
                state["success_bags"] = list(version.success_bags)
            if version.grown:  # live episodes are in no bag: keep the evidence itself
                state["evidence_file"] = save_evidence(
                    version.evidence, self.config.state_file + ".evidence.safetensors"
                )
            if version.model is not None:  # a refit: keep its result, not its 30 s of work
                state["refit_steps"] = version.refit_steps
                state["hyperparameters_file"] = save_hyperparameters(
                    version.model,
                    self.config.state_file + ".hyperparameters.safetensors",
                    self.loaded.checkpoint_id,
                )
            tmp = Path(self.config.state_file + ".tmp")
            tmp.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(state))
            tmp.replace(self.config.state_file)
            self.state_error = ""
        except OSError as exc:  # the version is in force; only its memory across respawns failed
            self.state_error = f"cannot write {self.config.state_file}: {exc}"

    def swap(
        self,
        bag_paths,
        max_rollouts: int = 0,
        which: str = "both",
        seed: int = -1,
        refit_steps: int = 0,
        hyper: DLGPDModel | None = None,
    ) -> EvidenceVersion:
        """Build and install a version from bags (see prepare)."""
        return self._build_and_install(
            lambda: self.prepare(bag_paths, max_rollouts, which, seed, refit_steps, hyper),
            "build this evidence",
        )

    def start(self) -> tuple[EvidenceVersion, str]:
        """The evidence at start: the remembered swap if there is a usable one, else the params."""
        c = self.config
        start = "transition" if c.labels else "both"  # labels: the success model is the file's
        if c.state_file and Path(c.state_file).is_file():
            try:
                state = json.loads(Path(c.state_file).read_text())
                if c.labels and "success_model" in state:  # a reward swap is remembered too
                    success = SuccessModel.from_dict(state["success_model"])
                    self._start_success, self._start_bags = success, tuple(state["success_bags"])
                hyper = None
                if "hyperparameters_file" in state:
                    hyper = load_hyperparameters(
                        self.loaded.model,
                        state["hyperparameters_file"],
                        self.loaded.checkpoint_id,
                    )
                steps = int(state.get("refit_steps", 0)) if hyper is not None else 0
                if "evidence_file" in state:
                    version = self._restore_grown(state, hyper, steps)
                    return version, f"restored the grown evidence from {state['evidence_file']}"
                max_rollouts = int(state["max_rollouts"])
                version = self.swap(state["bag_paths"], max_rollouts, start, -1, steps, hyper)
                return version, f"restored the last swap from {c.state_file}"
            except (SwapError, KeyError, ValueError, TypeError, OSError) as exc:
                note = f"ignored {c.state_file} ({exc}); "
        else:
            note = ""
        version = self.swap(
            list(c.evidence), c.max_rollouts, start, c.evidence_seed, c.refit_steps
        )
        return version, note + "evidence from the parameters"

    def _restore_grown(
        self, state: dict, hyper: DLGPDModel | None, refit_steps: int
    ) -> EvidenceVersion:
        evidence = load_evidence(state["evidence_file"])
        if evidence.checkpoint_id != self.loaded.checkpoint_id:
            raise SwapError(
                f"saved evidence is of model {evidence.checkpoint_id}, "
                f"not {self.loaded.checkpoint_id}"
            )
        version = self._conditioned(
            evidence,
            tuple(state["bag_paths"]),
            0,
            time.monotonic(),
            grown=True,
            model=hyper,
            refit_steps=refit_steps,
        )
        self._current = version
        return version


def _check_refit_steps(steps: int) -> None:
    if not 0 <= steps <= MAX_REFIT_STEPS:
        raise SwapError(f"refit_steps must be in [0, {MAX_REFIT_STEPS}], got {steps}")


def _combine(current: Evidence, new: Evidence, which: str, checkpoint: str) -> Evidence:
    """Keep the current evidence of the model that is not being swapped."""
    t, r = (new, current) if which == "transition" else (current, new)
    parts = (t.states, t.actions, t.next_states, r.reward_states, r.reward_actions, r.rewards)
    return Evidence(
        *parts,
        evidence_id=_digest(*parts, extra=checkpoint),
        sources=tuple(dict.fromkeys(t.sources + r.sources)),
        rollouts=t.rollouts,
        checkpoint_id=checkpoint,
        variants=t.variants,
        segments=t.segments,
    )
