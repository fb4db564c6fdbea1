"""Evidence swaps: validation failures leave the old evidence in force; partial swaps."""

import shutil

import pytest
from gp_dynamics.model import load_model
from gp_dynamics.store import EvidenceStore, GPDynamicsConfig, SwapError

from conftest import REPO, other_task_bag
from recording.bag import BagWriter, TopicSpec


@pytest.fixture(scope="module")
def loaded():
    return load_model(REPO / "models" / "pendulum")


def make_store(loaded, root, **kw):
    config = GPDynamicsConfig(bag_root=str(root), evidence=("explore_standard",), **kw)
    return EvidenceStore(loaded, config)


def test_swaps_fail_cleanly_and_keep_the_old_evidence(loaded, evidence_bags, tmp_path):
    root = evidence_bags["root"]
    store = make_store(loaded, root, max_rollouts=4)
    version, how = store.start()
    assert version.evidence.rollouts == 4 and "parameters" in how
    old = store.current.evidence_id
    (root / "corrupt").mkdir(exist_ok=True)
    (root / "corrupt" / "corrupt_0.mcap").write_bytes(b"\x89MCAP0\r\n" + b"garbage" * 100)
    if not (root / "empty").exists():
        BagWriter(
            root / "empty", [TopicSpec("/sim/step", "dlgpd_interfaces/msg/StepInfo")]
        ).close()
    if not (root / "cartpole").exists():
        other_task_bag(evidence_bags["standard"], root / "cartpole")
    cases = {
        "missing": (["no_such_bag"], "does not exist"),
        "outside": (["../" + tmp_path.name], "outside the bag root"),
        "corrupt": (["corrupt"], "cannot use"),
        "empty": (["empty"], "no camera/image_raw topic"),
        "task": (["cartpole"], "task 'cartpole'"),
        "none": ([], "no bag paths"),
        "long": (["x" * 100_000], "100000 characters"),
        "nul": (["explore_standard\x00"], "control characters"),
        "component": (["a" * 300], "name longer than 255"),
        "many": (["explore_standard"] * 65, "at most 64 bag paths"),
    }
    for name, (paths, reason) in cases.items():
        with pytest.raises(SwapError, match=reason):
            store.swap(paths, 4)
        assert store.current.evidence_id == old, name
    with pytest.raises(SwapError, match="model must be one of"):
        store.swap(["explore_mass_1.5"], 4, "dynamics")
    with pytest.raises(SwapError, match="bag paths must be strings"):
        store.swap([None], 4)


def test_partial_swap_keeps_the_other_model_and_state_file_restores(
    loaded, evidence_bags, tmp_path
):
    root = evidence_bags["root"]
    state = tmp_path / "state.json"
    store = make_store(loaded, root, max_rollouts=3, state_file=str(state))
    base, _ = store.start()
    swapped = store.swap(["explore_mass_1.5"], 3, "transition")
    assert swapped.evidence_id != base.evidence_id
    assert swapped.evidence.variants == ("mass_1.5",)
    assert swapped.evidence.rewards.equal(base.evidence.rewards)  # reward evidence kept
    assert not swapped.evidence.next_states.equal(base.evidence.next_states)
    assert state.is_file()
    # a restarted node comes back with the last successful swap
    restarted = make_store(loaded, root, max_rollouts=3, state_file=str(state))
    version, how = restarted.start()
    assert "restored" in how and version.bag_paths == ("explore_mass_1.5",)
    # a damaged state file is ignored (with a note), the parameters are used
    state.write_text("{not json")
    version, how = make_store(loaded, root, max_rollouts=3, state_file=str(state)).start()
    assert "ignored" in how and version.bag_paths == ("explore_standard",)


def test_bag_root_symlink_escape_is_refused(loaded, evidence_bags, tmp_path):
    root = tmp_path / "root"
    root.mkdir()
    shutil.copytree(evidence_bags["standard"], root / "explore_standard")
    (root / "link").symlink_to(evidence_bags["mass_1.5"])
    store = make_store(loaded, root, max_rollouts=2)
    store.start()
    with pytest.raises(SwapError, match="outside the bag root"):
        store.swap(["link"], 2)


def _success_file(loaded, bag, path, frames: int):
    """A success.json fitted to the first ``frames`` labelled frames of ``bag``."""
    import json

    from gp_dynamics.success import fit_success, labelled_latents

    from recording.dataset import load_episodes

    s, a, y = labelled_latents(loaded.model, load_episodes(bag).episodes, True)
    model = fit_success(s[:frames], a[:frames], y[:frames])
    record = {
        "model_checkpoint_id": loaded.checkpoint_id,
        "unlabelled": "failed",
        "l2": 1e-2,
        "curvature": 10.0,
        "success_model": model.to_dict(),
    }
    path.write_text(json.dumps(record))
    return path


def test_reward_labels_use_no_recorded_reward_and_a_reward_swap_refits_the_success_model(
    loaded, evidence_bags, labelled_bag, tmp_path
):
    import json

    import torch

    root = evidence_bags["root"]
    success = _success_file(loaded, labelled_bag, tmp_path / "success.json", 120)
    state = tmp_path / "state.json"
    kw = dict(max_rollouts=4, reward="labels", success_model=str(success), state_file=str(state))
    store = make_store(loaded, root, **kw)
    base, _ = store.start()
    # the recorded rewards are gone from the evidence and the reward snapshot is zero
    assert base.success is not None and bool((base.evidence.rewards == 0).all())
    assert float(base.reward.weights.abs().sum()) == 0.0 and base.reward.points.shape[1] == 1
    # an unlabelled bag cannot be reward evidence: refused, the old version stays
    with pytest.raises(SwapError, match="cannot fit a success model"):
        store.swap(["explore_standard"], 4, "reward")
    assert store.current is base
    swapped = store.swap([labelled_bag.name], 0, "reward")
    assert swapped.evidence_id != base.evidence_id  # a new version for the planners
    assert swapped.transition is base.transition  # the transitions are untouched
    assert not torch.equal(
        torch.from_numpy(swapped.success.weights), torch.from_numpy(base.success.weights)
    )
    assert swapped.success_bags == (labelled_bag.name,)
    # a transition swap keeps the swapped success model
    moved = store.swap(["explore_mass_1.5"], 3, "transition")
    assert moved.success is swapped.success and moved.evidence.variants == ("mass_1.5",)
    # a restarted node comes back with both
    again, how = make_store(loaded, root, **kw).start()
    assert "restored" in how and again.evidence_id == moved.evidence_id
    # a success model of another checkpoint is refused at start
    record = json.loads(success.read_text())
    other = tmp_path / "other.json"
    other.write_text(json.dumps(record | {"model_checkpoint_id": "0123456789abcdef"}))
    with pytest.raises(ValueError, match="belongs to model 0123456789abcdef"):
        make_store(loaded, root, reward="labels", success_model=str(other))
    with pytest.raises(ValueError, match="not a usable success.json"):
        make_store(loaded, root, reward="labels", success_model=str(tmp_path / "none.json"))


def test_terminal_value_is_fitted_per_version_and_travels_in_the_snapshot(loaded, evidence_bags):
    import json

    import torch
    from gp_dynamics.snapshot_msg import msg_to_value, snapshot_msg

    model = loaded.model
    store = make_store(loaded, evidence_bags["root"], max_rollouts=4, value_gamma=0.9)
    version, _ = store.start()
    value = version.value
    assert value is not None and value.latent_dim == model.latent_dim
    assert value.info["config"]["gamma"] == 0.9
    msg = snapshot_msg(version, loaded.checkpoint_id, "sparse", model.latent_dim, 1)
    back = msg_to_value(msg)
    states = version.evidence.states[:20]
    torch.testing.assert_close(back(states), value(states))
    swapped = store.swap(["explore_mass_1.5"], 4)
    assert swapped.value is not None and not torch.equal(swapped.value(states), value(states))
    for text, reason in (("{", "not a usable"), ('{"points": [[1.0]]}', "not a usable")):
        msg.value = text
        with pytest.raises(ValueError, match=reason):
            msg_to_value(msg)
    small = value.to_dict() | {"points": [p[:2] for p in value.to_dict()["points"]]}
    small["lengthscale"] = small["lengthscale"][:2]
    msg.value = json.dumps(small)
    with pytest.raises(ValueError, match="latent size 2"):
        msg_to_value(msg)
    plain, _ = make_store(loaded, evidence_bags["root"], max_rollouts=4, value_gamma=0.0).start()
    assert plain.value is None
    assert msg_to_value(snapshot_msg(plain, "", "sparse", model.latent_dim, 1)) is None
    with pytest.raises(ValueError, match="value_gamma"):
        GPDynamicsConfig(value_gamma=1.0)


def test_a_swap_from_a_bag_still_being_recorded_uses_its_complete_episodes_and_says_so(
    loaded, evidence_bags
):
    """Evidence from a file without its MCAP footer (its recorder still writing, or killed) is
    built from the complete episodes so far, and the version's note names the file; a finished
    bag's version has no note, and neither does one grown from it."""
    root = evidence_bags["root"]
    store = make_store(loaded, root, max_rollouts=4)
    version, _ = store.start()
    assert version.note == ""
    (source,) = (root / "explore_standard").glob("*.mcap")
    partial = root / "still_recording"
    partial.mkdir(exist_ok=True)
    data = source.read_bytes()
    (partial / source.name).write_bytes(data[: int(len(data) * 0.6)])
    whole = store.swap(["explore_standard"])
    assert whole.note == ""
    version = store.swap(["still_recording"])
    assert 1 <= version.evidence.rollouts < whole.evidence.rollouts
    assert "no MCAP footer" in version.note and source.name in version.note
    grown, appended, _ = store.grow(["explore_standard"], 2)
    assert appended == 2 and grown.note == ""
    grown, _, _ = store.grow(["still_recording"], 1)
    assert "no MCAP footer" in grown.note


def test_a_refit_swap_is_a_new_version_and_a_restart_restores_its_hyperparameters(
    loaded, evidence_bags, tmp_path
):
    """refit_steps: the same bags conditioned with refitted hyperparameters are another
    version (other lengthscales in the snapshot, another id); the state file keeps the refit's
    result, so a restarted store comes back with the same version without refitting; a growth
    keeps the hyperparameters in force; bad step counts are refused, the old version stays."""
    import torch
    from gp_dynamics.store import MAX_REFIT_STEPS

    root = evidence_bags["root"]
    state = tmp_path / "state.json"
    store = make_store(loaded, root, max_rollouts=3, state_file=str(state), refit_points=50)
    plain, _ = store.start()
    assert plain.refit_steps == 0 and plain.model is None
    refitted = store.swap(["explore_standard"], 3, refit_steps=5)
    assert refitted.evidence.evidence_id == plain.evidence.evidence_id  # the same transitions
    assert refitted.evidence_id != plain.evidence_id  # but another version
    assert refitted.refit.steps == 5 and refitted.refit.points == (50, 50)
    assert refitted.refit.transition_nll[1] < refitted.refit.transition_nll[0]
    assert not torch.equal(refitted.transition.lengthscale, plain.transition.lengthscale)
    assert refitted.refit_steps == 5
    # the trained model is untouched: a plain swap of the same bags is the first version again
    assert store.swap(["explore_standard"], 3).evidence_id == plain.evidence_id
    store.swap(["explore_standard"], 3, refit_steps=5)
    restarted = make_store(loaded, root, max_rollouts=3, state_file=str(state), refit_points=50)
    version, how = restarted.start()
    assert "restored" in how and version.refit is None  # read back, not refitted again
    assert version.evidence_id == refitted.evidence_id and version.refit_steps == 5
    torch.testing.assert_close(version.transition.weights, refitted.transition.weights)
    grown, _, _ = restarted.grow(["explore_mass_1.5"], 2)
    assert grown.refit_steps == 5 and grown.hyper_id == refitted.hyper_id
    for steps in (-1, MAX_REFIT_STEPS + 1):
        with pytest.raises(SwapError, match="refit_steps must be in"):
            restarted.swap(["explore_standard"], 3, refit_steps=steps)
        assert restarted.current is grown
    # a hyperparameter file of another model is ignored with a note: the parameters are used
    (tmp_path / "state.json.hyperparameters.safetensors").write_bytes(b"not safetensors")
    version, how = make_store(loaded, root, max_rollouts=3, state_file=str(state)).start()
    assert "ignored" in how and version.refit_steps == 0
