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
