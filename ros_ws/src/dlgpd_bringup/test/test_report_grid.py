"""The report's grid and cache keys (no commands run): which cells exist, and that a key changes
exactly when something the cell reads or runs changes."""

from dataclasses import replace
from pathlib import Path

from dlgpd_bringup.report import SCALES, Cell, Plan, build_cells, cell_command, cell_key

CACHE = Path("/cache")


def _plan(scale="full", digests=None):
    plan = Plan(SCALES[scale], "models/pendulum", "abc123", "pendulum", {}, cache=str(CACHE))
    variants = {"standard", *plan.scale.variants}
    plan.bags = {v: f"bags/report_{v}" for v in variants} | {
        "train": "bags/pendulum_train",
        "labels": "bags/report_labels",
    }
    plan.digests = digests or {v: f"sha-{v}" for v in variants} | {
        "train": "sha-train",
        "labels": "sha-labels",
    }
    plan.cells = build_cells(plan.scale)
    return plan


def test_full_grid_has_every_cell_of_issue_12():
    plan = _plan()
    cells = plan.cells
    # standard: matching only; other variants: matching and standard evidence; 6 sizes x 3 draws,
    # GP and neural; 3 yardsticks per variant; the method rows: CEM and iLQR per variant and
    # draw, labels and policy per draw on the standard pendulum
    assert len(cells) == 36 + 3 * 72 + 4 * 3 + 4 * 3 * 2 + 2 * 3
    assert len({cell_key(c, plan, CACHE) for c in cells}) == len(cells), "keys are unique"
    gp = [c for c in cells if c.kind == "gp"]
    assert {c.rollouts for c in gp} == {5, 10, 20, 50, 100, 200}
    assert {(c.variant, c.evidence) for c in gp} == {
        ("standard", "matching"),
        *(
            (v, e)
            for v in ("mass_0.2", "mass_1.5", "inverted_action")
            for e in ("matching", "standard")
        ),
    }
    perfect = [c for c in cells if c.kind == "perfect"]
    assert sorted({c.cem for c in perfect}) == ["fast", "paper"]
    methods = [c for c in cells if c.kind == "method"]
    assert {(c.method, c.rollouts, c.evidence) for c in methods} == {
        ("cem", 50, "matching"),
        ("ilqr", 50, "matching"),
    }
    assert {c.variant for c in cells if c.kind in ("labels", "policy")} == {"standard"}
    assert not [
        c for c in build_cells(SCALES["quick"]) if c.kind in ("method", "labels", "policy")
    ]


def test_method_rows_run_the_method_on_the_grid_evidence():
    plan = _plan()
    ilqr = cell_command(
        Cell("method", "mass_1.5", "matching", 50, 1, method="ilqr"), plan, CACHE, Path("o")
    )
    assert ilqr[ilqr.index("--method") + 1] == "ilqr"
    assert ilqr[ilqr.index("--evidence") + 1] == "bags/report_mass_1.5"
    labels_cell = Cell("labels", "standard", "matching", 50, 0)
    labels = cell_command(labels_cell, plan, CACHE, Path("o"))
    success = Path(labels[labels.index("--success-model") + 1])
    assert success.parent == CACHE and "sha-labels"[:16] in success.name
    key = cell_key(labels_cell, plan, CACHE)
    assert cell_key(labels_cell, _plan(digests=plan.digests | {"labels": "new"}), CACHE) != key
    policy = [c for c in plan.cells if c.kind == "policy"]
    files = [cell_command(c, plan, CACHE, Path("o")) for c in policy]
    assert all(f[f.index("--method") + 1] == "policy" for f in files)
    assert len({f[f.index("--policy") + 1] for f in files}) == 3, "one policy per draw"


def test_commands_use_the_live_settings_and_the_right_pool():
    plan = _plan()
    matching = cell_command(Cell("gp", "mass_1.5", "matching", 20, 2), plan, CACHE, Path("o.json"))
    standard = cell_command(Cell("gp", "mass_1.5", "standard", 20, 2), plan, CACHE, Path("o.json"))
    for argv in (matching, standard):
        assert argv[:1] == ["evaluate"] and "--variant" in argv
        assert argv[argv.index("--cem") + 1] == "fast"
        assert argv[argv.index("--posterior") + 1] == "sparse"
        assert argv[argv.index("--evidence-seed") + 1] == "2"
        assert argv[argv.index("--max-rollouts") + 1] == "20"
    assert matching[matching.index("--evidence") + 1] == "bags/report_mass_1.5"
    assert standard[standard.index("--evidence") + 1] == "bags/report_standard"
    neural = cell_command(Cell("neural", "mass_1.5", "matching", 20, 2), plan, CACHE, Path("o"))
    assert "--neural" in neural
    still = cell_command(Cell("still", "mass_1.5"), plan, CACHE, Path("o"))
    assert still[0] == "yardstick" and "--still" in still


def test_cache_key_changes_with_what_the_cell_reads_and_nothing_else():
    plan = _plan()
    cell = Cell("neural", "mass_1.5", "matching", 50, 1)
    key = cell_key(cell, plan, CACHE)
    assert cell_key(cell, _plan(), CACHE) == key, "stable across runs"
    other_pool = _plan(digests=plan.digests | {"mass_1.5": "changed"})
    assert cell_key(cell, other_pool, CACHE) != key
    other_train = _plan(digests=plan.digests | {"train": "changed"})
    assert cell_key(cell, other_train, CACHE) != key, "the baseline's training data matters"
    unrelated = _plan(digests=plan.digests | {"inverted_action": "changed"})
    assert cell_key(cell, unrelated, CACHE) == key
    assert cell_key(replace(cell, draw=2), plan, CACHE) != key
    other_model = _plan()
    other_model.checkpoint_id = "def456"
    assert cell_key(cell, other_model, CACHE) != key
