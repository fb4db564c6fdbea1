"""`dlgpd report` end to end at its test scale: real exploration bags, real evaluate / yardstick /
train-neural commands, the cache, the figures, the animated trial and both pages."""

import json
import os
import subprocess

import pytest
from PIL import Image

from conftest import REPO, images_shown
from dlgpd_bringup.report_figures import horizons_shown
from planner.policies import PlannerConfig

pytestmark = pytest.mark.slow


def report(tmp_path, *extra):
    env = dict(os.environ)
    env.pop("ROS_DOMAIN_ID", None)  # explore picks a private domain
    return subprocess.run(
        [str(REPO / "dlgpd"), "report", "--scale", "test", "--out", str(tmp_path / "out"),
         "--cache", str(tmp_path / "cache"), "--bag-root", str(tmp_path / "bags"), *extra],
        capture_output=True, text=True, timeout=900, cwd=REPO, env=env,
    )  # fmt: skip


def test_report_computes_every_cell_once_and_writes_pages(tmp_path):
    first = report(tmp_path)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    out = tmp_path / "out"
    data = json.loads((out / "report.json").read_text())
    kinds = sorted({c["kind"] for c in data["cells"]})
    assert kinds == ["gp", "labels", "method", "neural", "perfect", "policy", "still"]
    # test scale: mass_1.5, 5 rollouts, 1 draw x 1 seed: GP and neural on matching and
    # standard evidence, the two perfect-model settings and hanging still; the method rows:
    # iLQR, planning on labels and a learned policy on the matching evidence
    assert len(data["cells"]) == 10
    assert data["meta"]["cells_computed"] == 10
    for cell in data["cells"]:
        assert cell["trials"] == 1 and len(cell["returns"]) == 1
        assert -2000 < cell["mean_return"] <= 0
    v = data["summary"]["mass_1.5"]
    assert set(v["gp"]) == {"matching", "standard"} and set(v["neural"]) == {
        "matching",
        "standard",
    }
    assert v["gp"]["matching"]["5"]["adaptation_s"] > 0
    assert v["neural"]["matching"]["5"]["adaptation_s"] > 0
    assert {"perfect_fast", "perfect_paper", "still"} <= set(v)
    assert data["winners"]["mass_1.5"]["5"] in ("gp", "neural")
    assert set(v["methods"]) == {"ilqr", "labels", "policy"}
    assert all(m["trials"] == 1 and m["rollouts"] == 5 for m in v["methods"].values())
    labels = next(c for c in data["cells"] if c["kind"] == "labels")
    assert "--success-model" in data["meta"]["commands"]["labels mass_1.5 N=5 draw 0"]
    assert labels["plan_ms_p95"] > 0
    success = data["meta"]["success_model"]
    assert success["labels"]["solved"] > 0 and success["labels"]["failed"] > 0
    assert data["meta"]["policies"][0]["train_seconds"] > 0
    assert "learn policy mass_1.5 N=5 draw 0" in data["meta"]["commands"]
    # figures: real PNGs of the expected kind, the GIF has one frame per planned step
    for name in ("returns", "success", "latent", "timing"):
        with Image.open(out / data["figures"][name]) as img:
            assert img.format == "PNG" and img.width >= 300 and img.height >= 200
    anim = data["figures"]["animations"]["mass_1.5"]
    with Image.open(out / anim["path"]) as gif:
        assert gif.format == "GIF" and gif.n_frames == 12 == anim["frames"]
        shown = horizons_shown(PlannerConfig().horizon)
        assert len(shown) == 4 and gif.width == 128 * 5  # camera + planned-future tiles
    page = (out / "index.html").read_text()
    for rel in [data["figures"][n] for n in ("returns", "success", "latent", "timing")]:
        assert f"src='{rel}'" in page
    assert "<h2>mass_1.5</h2>" in page and "dlgpd evaluate" in page
    md = (out / "report.md").read_text()
    assert "| evidence rollouts |" in md and "perfect model, paper CEM" in md
    assert "| method, 5 matching rollouts |" in md and "| iLQR |" in md
    assert "| CEM+iLQR (the grid's default) |" in md and "learned policy" in page
    assert "GP with 5 matching rollouts against the perfect model: " in md
    # as a reader sees it: headless Chromium shows every figure and the animation
    shown = images_shown(out / "index.html")
    assert shown["title"] == "DLGPD report" and "mass_1.5" in shown["headings"]
    expected = {data["figures"][n] for n in ("returns", "success", "latent", "timing")}
    expected.add(anim["path"])
    assert {i["src"] for i in shown["images"]} == expected
    for image in shown["images"]:
        assert image["complete"] and image["width"] >= 300 and image["height"] >= 100, image

    second = report(tmp_path)
    assert second.returncode == 0, second.stderr[-3000:]
    again = json.loads((out / "report.json").read_text())
    assert again["meta"]["cells_computed"] == 0, "a second run recomputes nothing"
    assert [c["returns"] for c in again["cells"]] == [c["returns"] for c in data["cells"]]

    # a cell whose record is gone is the only one computed again
    cached = sorted((tmp_path / "cache").glob("*.json"))
    records = [
        p
        for p in cached
        if json.loads(p.read_text()).get("report_cell", {}).get("kind") == "still"
    ]
    records[0].unlink()
    third = report(tmp_path)
    assert third.returncode == 0, third.stderr[-3000:]
    assert json.loads((out / "report.json").read_text())["meta"]["cells_computed"] == 1
