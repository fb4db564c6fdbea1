"""`dlgpd report`'s numbers and figures, from the cached cell records only.

``tabulate`` turns cell records into the report's tables (mean, spread and success ratio per
cell over evidence draws x start seeds); ``draw_all`` writes the PNG figures and the animated
trials. Figure letters follow issue 12: (a) return vs evidence rollouts with (d) the
yardstick lines, (b) success ratios, (c) the latent space, (e) plan and adaptation time, (f)
one trial per variant with the decoder's images of the planned future.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

FIGURE_DPI = 100


def horizons_shown(horizon: int) -> list[int]:
    """The planned-future steps drawn beside each camera frame: the first, a third, two thirds
    and the last step of a plan of ``horizon`` steps (1, 3, 7, 10 for 10)."""
    return sorted({1, *(max(1, round(horizon * k / 3)) for k in (1, 2, 3))})


def _episodes(record: dict) -> list[dict]:
    """A cell record's episodes: evaluate writes them at top level, yardstick per variant."""
    if "episodes" in record:
        return record["episodes"]
    (inner,) = [v for v in record.values() if isinstance(v, dict) and "episodes" in v]
    return inner["episodes"]


def tabulate(plan, records: dict) -> dict:
    """Per-cell rows and per-variant summaries (returns over draws x seeds pooled)."""
    rows = []
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for cell in plan.cells:
        record = records[cell]
        episodes = _episodes(record)
        returns = [float(e["return"]) for e in episodes]
        row = {
            "kind": cell.kind,
            "variant": cell.variant,
            "evidence": cell.evidence,
            "rollouts": cell.rollouts,
            "draw": cell.draw,
            "cem": cell.cem,
            "method": cell.method,
            "returns": returns,
            "successes": int(sum(bool(e["success"]) for e in episodes)),
            "trials": len(episodes),
            "mean_return": float(np.mean(returns)),
            "plan_ms_p50": float(np.median([e.get("plan_ms_p50", 0.0) for e in episodes])),
            "plan_ms_p95": float(np.max([e.get("plan_ms_p95", 0.0) for e in episodes])),
            "adaptation_s": record.get("adaptation_s"),
            "seconds": record.get("report_cell", {}).get("seconds"),
        }
        rows.append(row)
        key = (cell.kind, cell.variant, cell.evidence, cell.rollouts, cell.cem, cell.method)
        groups[key].append(row)
    summary: dict = {}
    for (kind, variant, evidence, rollouts, cem, method), members in groups.items():
        returns = [r for m in members for r in m["returns"]]
        entry = {
            "mean": float(np.mean(returns)),
            "std": float(np.std(returns)),
            "successes": sum(m["successes"] for m in members),
            "trials": sum(m["trials"] for m in members),
            "plan_ms_p50": float(np.median([m["plan_ms_p50"] for m in members])),
            "plan_ms_p95": float(np.max([m["plan_ms_p95"] for m in members])),
            "adaptation_s": _mean_or_none([m["adaptation_s"] for m in members]),
        }
        entry["success_ratio"] = entry["successes"] / max(1, entry["trials"])
        v = summary.setdefault(variant, {})
        if kind in ("gp", "neural"):
            v.setdefault(kind, {}).setdefault(evidence, {})[str(rollouts)] = entry
        elif kind in ("method", "labels", "policy"):  # the method rows, at one evidence size
            entry["rollouts"] = rollouts
            v.setdefault("methods", {})[method if kind == "method" else kind] = entry
        elif kind == "perfect":
            v[f"perfect_{cem}"] = entry
        else:
            v["still"] = entry
    winners = {}
    for variant, v in summary.items():
        if "neural" not in v:
            continue
        winners[variant] = {
            n: ("gp" if g["mean"] >= v["neural"]["matching"][n]["mean"] else "neural")
            for n, g in v["gp"]["matching"].items()
        }
    return {"cells": rows, "summary": summary, "winners": winners}


def _mean_or_none(values):
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


STYLES = {  # (kind, evidence) -> line style
    ("gp", "matching"): dict(color="C0", ls="-", marker="o", label="GP, matching evidence"),
    ("gp", "standard"): dict(color="C0", ls="--", marker="s", label="GP, standard evidence"),
    ("neural", "matching"): dict(
        color="C1", ls="-", marker="^", label="neural, fine-tuned on matching"
    ),
    ("neural", "standard"): dict(
        color="C1", ls="--", marker="v", label="neural, fine-tuned on standard"
    ),
}


def _log_sizes(ax, sizes) -> None:
    """Log x axis labelled with the evidence sizes only (no minor-tick labels)."""
    from matplotlib.ticker import NullFormatter

    ax.set_xscale("log")
    ax.set_xticks(sizes, [str(n) for n in sizes])
    ax.xaxis.set_minor_formatter(NullFormatter())


def figure_returns(plan, numbers: dict, path: Path) -> None:
    """(a) + (d): mean return (+- std over draws x seeds) vs evidence rollouts per variant."""
    plt = _plt()
    variants = plan.scale.variants
    width = max(9.0, 4.2 * len(variants))  # room for the legend under a single panel too
    fig, axes = plt.subplots(1, len(variants), figsize=(width, 3.8), squeeze=False)
    for ax, variant in zip(axes[0], variants, strict=True):
        v = numbers["summary"][variant]
        for (kind, evidence), style in STYLES.items():
            series = v.get(kind, {}).get(evidence)
            if not series:
                continue
            sizes = sorted(series, key=int)
            x = [int(n) for n in sizes]
            ax.errorbar(
                x,
                [series[n]["mean"] for n in sizes],
                yerr=[series[n]["std"] for n in sizes],
                capsize=3,
                ms=4,
                **style,
            )
        for key, colour, label in (
            ("perfect_fast", "green", "perfect model, live CEM"),
            ("perfect_paper", "darkgreen", "perfect model, paper CEM"),
            ("still", "grey", "hanging still"),
        ):
            if key in v:
                ax.axhline(v[key]["mean"], color=colour, ls=":", lw=1.5, label=label)
        _log_sizes(ax, plan.scale.sizes)
        ax.set_title(variant)
        ax.set_xlabel("evidence rollouts")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("return (150 steps)")
    handles, labels = axes[0][-1].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.16, 1, 1))
    fig.savefig(path, dpi=FIGURE_DPI)
    plt.close(fig)


def figure_success(plan, numbers: dict, path: Path) -> None:
    """(b): success ratio per cell (rows: variant x method x evidence, columns: sizes)."""
    plt = _plt()
    rows, labels = [], []
    for variant in plan.scale.variants:
        v = numbers["summary"][variant]
        for kind in ("gp", "neural"):
            for evidence in ("matching", "standard"):
                series = v.get(kind, {}).get(evidence)
                if series:
                    rows.append([series[str(n)]["success_ratio"] for n in plan.scale.sizes])
                    labels.append(f"{variant}: {kind}, {evidence}")
    data = np.array(rows)
    fig, ax = plt.subplots(
        figsize=(max(6.0, 1.2 * len(plan.scale.sizes) + 3.5), 0.35 * len(rows) + 1.4)
    )
    ax.imshow(data, vmin=0, vmax=1, cmap="RdYlGn", aspect="auto")
    for i in range(data.shape[0]):
        for j in range(data.shape[1]):
            ax.text(j, i, f"{data[i, j]:.2f}", ha="center", va="center", fontsize=8)
    ax.set_xticks(range(len(plan.scale.sizes)), [str(n) for n in plan.scale.sizes])
    ax.set_yticks(range(len(labels)), labels, fontsize=8)
    ax.set_xlabel("evidence rollouts")
    ax.set_title("success ratio per cell (swing-up held to the end)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=FIGURE_DPI)
    plt.close(fig)


def figure_timing(plan, numbers: dict, path: Path) -> None:
    """(e): plan time per step and adaptation time vs evidence rollouts (matching evidence)."""
    plt = _plt()
    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.4))
    for variant in plan.scale.variants:
        v = numbers["summary"][variant]
        for kind, marker in (("gp", "o"), ("neural", "^")):
            series = v.get(kind, {}).get("matching")
            if not series:
                continue
            sizes = sorted(series, key=int)
            x = [int(n) for n in sizes]
            if kind == "gp":
                left.plot(x, [series[n]["plan_ms_p50"] for n in sizes], marker=marker,
                          label=f"{variant} p50")  # fmt: skip
                left.plot(x, [series[n]["plan_ms_p95"] for n in sizes], marker=marker, ls=":",
                          label=f"{variant} p95 (worst trial)")  # fmt: skip
            right.plot(x, [series[n]["adaptation_s"] or 0.0 for n in sizes], marker=marker,
                       label=f"{variant}, {'GP condition' if kind == 'gp' else 'neural fine-tune'}")  # fmt: skip
    left.set_title("GP plan time per step (offline, 1 thread, 35 ms budget)", fontsize=9)
    left.set_ylabel("ms")
    right.set_title("adaptation to the evidence (encode + condition / fine-tune)", fontsize=9)
    right.set_ylabel("s")
    for ax in (left, right):
        _log_sizes(ax, plan.scale.sizes)
        ax.set_xlabel("evidence rollouts")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=FIGURE_DPI)
    plt.close(fig)


def figure_latent(loaded, bag: str, path: Path, rollouts: int = 100) -> None:
    """(c): encoder means of a pool's observations, coloured by the true angle and velocity."""
    from gp_dynamics.data import load_rollouts

    plt = _plt()
    model = loaded.model
    pool = load_rollouts([bag], model.network.resolution, rollouts)
    obs = pool.observations(slice(None))
    e, t1 = obs.shape[:2]
    with torch.no_grad():
        z = model.encode_mean(obs.reshape(e * t1, *obs.shape[2:])).numpy()
    states = pool.states[:, 1:].reshape(e * t1, -1).numpy()
    joints = states.shape[1] // 2
    angle = np.angle(np.exp(1j * states[:, 0]))  # wrapped to (-pi, pi], 0 = upright
    velocity = states[:, joints]
    if z.shape[1] > 3:  # first three principal axes
        centred = z - z.mean(0)
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        z = centred @ vt[:3].T
    fig = plt.figure(figsize=(10, 4.4))
    for i, (values, cmap, name) in enumerate(
        ((angle, "twilight", "angle (rad, 0 upright)"), (velocity, "coolwarm", "velocity (rad/s)"))
    ):
        if z.shape[1] >= 3:
            ax = fig.add_subplot(1, 2, i + 1, projection="3d")
            sc = ax.scatter(z[:, 0], z[:, 1], z[:, 2], c=values, cmap=cmap, s=2)
        else:
            ax = fig.add_subplot(1, 2, i + 1)
            sc = ax.scatter(z[:, 0], z[:, 1] if z.shape[1] > 1 else 0 * z[:, 0], c=values,
                            cmap=cmap, s=2)  # fmt: skip
        fig.colorbar(sc, ax=ax, shrink=0.7, label=name)
        ax.set_title(f"latent means, coloured by {name.split(' ')[0]}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=FIGURE_DPI)
    plt.close(fig)


def trial_animation(plan, loaded, variant: str, rollouts: int, path: Path, steps: int) -> dict:
    """(f): one offline trial (ROS-free env, the live planner's settings, start seed 0,
    matching evidence draw 0) as an animated GIF: each camera frame beside the decoder's
    images of the plan's predicted future at ``horizons_shown`` steps ahead."""
    from gp_dynamics.data import load_rollouts, select_rollouts
    from gp_dynamics.evidence import build_evidence
    from gp_dynamics.model import mean_snapshots
    from gp_dynamics.posterior import FusedMean
    from gp_dynamics.store import GPDynamicsConfig
    from gp_dynamics.value import attach_value
    from PIL import Image, ImageDraw

    from dlgpd_bringup.evaluate_cmd import CEM_PRESETS
    from dlgpd_bringup.evaluation import run_trial
    from planner.policies import PlannerConfig

    model = loaded.model
    pool = load_rollouts([plan.bags[variant]], model.network.resolution)
    chosen = select_rollouts(pool, rollouts, 0)
    evidence = build_evidence(model, chosen, checkpoint_id=loaded.checkpoint_id)
    fused = attach_value(
        FusedMean(*mean_snapshots(model, evidence, "sparse", GPDynamicsConfig.inducing_points)),
        evidence,
        GPDynamicsConfig.value_gamma,
    )
    cem = CEM_PRESETS["fast"]
    shown = horizons_shown(cem.horizon)
    frames: list[tuple[np.ndarray, list[np.ndarray]]] = []
    pending: dict = {}

    def on_plan(latent, actions):
        state = torch.from_numpy(latent).float().reshape(1, -1)
        future = []
        with torch.no_grad():
            for h, action in enumerate(actions, start=1):
                state, _ = fused(
                    torch.cat([state, torch.from_numpy(action).float().reshape(1, -1)], 1)
                )
                if h in shown:
                    image = torch.sigmoid(model.decoder(model.denormalise(state)))[0]
                    future.append(image[3:6].permute(1, 2, 0).numpy())  # the newer frame
        pending["future"] = future

    def on_frame(latent, action, state, image):
        frames.append((image, pending.pop("future", [])))

    trial = run_trial(loaded, fused, cem, variant, 0, steps, method=PlannerConfig.method,
                      plan_budget=PlannerConfig.plan_budget, on_frame=on_frame,
                      on_plan=on_plan, task=plan.task)  # fmt: skip
    size = 128
    images = []
    for k, (camera, future) in enumerate(frames):
        canvas = Image.new("RGB", (size * (1 + len(shown)), size + 16), "white")
        canvas.paste(Image.fromarray(camera).resize((size, size), Image.NEAREST), (0, 16))
        for i, img in enumerate(future):
            tile = Image.fromarray((np.clip(img, 0, 1) * 255).astype(np.uint8))
            canvas.paste(tile.resize((size, size), Image.NEAREST), (size * (i + 1), 16))
        draw = ImageDraw.Draw(canvas)
        draw.text((2, 2), f"{variant} step {k}", fill="black")
        for i, h in enumerate(shown):
            draw.text((size * (i + 1) + 2, 2), f"plan +{h}", fill="black")
        images.append(canvas)
    images[0].save(path, save_all=True, append_images=images[1:], duration=100, loop=0)
    return {"return": trial.total, "success": trial.success, "frames": len(images)}


def draw_all(plan, numbers: dict, loaded, out: Path, gif: bool = True) -> dict:
    """Every figure into ``out/figures``; returns {name: relative path} (and animation info)."""
    folder = out / "figures"
    folder.mkdir(parents=True, exist_ok=True)
    figures = {}
    for name, draw in (
        ("returns", figure_returns),
        ("success", figure_success),
        ("timing", figure_timing),
    ):
        draw(plan, numbers, folder / f"{name}.png")
        figures[name] = f"figures/{name}.png"
    figure_latent(loaded, plan.bags["standard"], folder / "latent.png")
    figures["latent"] = "figures/latent.png"
    figures["animations"] = {}
    if gif:
        cache = Path(plan.cache)
        small = [n for n in plan.scale.sizes if n <= 50]
        rollouts = max(small) if small else min(plan.scale.sizes)
        for variant in plan.scale.variants:
            key = hashlib.sha256(
                f"{plan.checkpoint_id} {plan.digests[variant]} {variant} {rollouts} "
                f"{plan.scale.steps}".encode()
            ).hexdigest()[:16]
            target = folder / f"trial_{variant}.gif"
            cached = cache / f"gif_{key}.gif"
            if cached.is_file() and cached.with_suffix(".json").is_file():
                shutil.copyfile(cached, target)
                info = json.loads(cached.with_suffix(".json").read_text())
            else:
                info = trial_animation(plan, loaded, variant, rollouts, target, plan.scale.steps)
                shutil.copyfile(target, cached)
                cached.with_suffix(".json").write_text(json.dumps(info))
            figures["animations"][variant] = {
                "path": f"figures/trial_{variant}.gif",
                "rollouts": rollouts,
                **info,
            }
    return figures
