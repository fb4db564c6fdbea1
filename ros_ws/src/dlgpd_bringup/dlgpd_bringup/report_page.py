"""`dlgpd report`'s pages: index.html, report.md and report.json, from the tabulated numbers.

Both pages show the same tables (one per variant: each evidence size x method, mean return
+- std over draws x seeds and successes), the yardsticks, the figures and the exact commands;
report.json holds every number the pages show, and every cell's returns.
"""

from __future__ import annotations

import html
import json
import time
from pathlib import Path

from planner.policies import PlannerConfig

METHODS = (
    ("gp", "matching", "GP, matching evidence"),
    ("gp", "standard", "GP, standard evidence"),
    ("neural", "matching", "neural, fine-tuned on matching"),
    ("neural", "standard", "neural, fine-tuned on standard"),
)
YARDSTICKS = (
    ("perfect_fast", f"perfect model, live CEM ({PlannerConfig().cem_size()})"),
    ("perfect_paper", "perfect model, paper CEM (1000 x 30, h20)"),
    ("still", "hanging still (zero torque)"),
)


def _cell_text(entry: dict | None) -> str:
    if not entry:
        return ""
    return f"{entry['mean']:.1f} ± {entry['std']:.1f} ({entry['successes']}/{entry['trials']})"


def variant_table(
    variant: str, v: dict, sizes: tuple[int, ...]
) -> tuple[list[str], list[list[str]]]:
    """Header and rows of one variant's table (cells as text)."""
    header = [
        "evidence rollouts",
        *[label for kind, ev, label in METHODS if v.get(kind, {}).get(ev)],
    ]
    header += ["GP condition s", "neural fine-tune s"] if "neural" in v else ["GP condition s"]
    rows = []
    for n in sizes:
        row = [str(n)]
        for kind, ev, _ in METHODS:
            series = v.get(kind, {}).get(ev)
            if series:
                row.append(_cell_text(series.get(str(n))))
        gp = v["gp"]["matching"].get(str(n), {})
        row.append(f"{gp.get('adaptation_s') or 0:.2f}")
        if "neural" in v:
            nn_ = v["neural"]["matching"].get(str(n), {})
            row.append(f"{nn_.get('adaptation_s') or 0:.2f}")
        rows.append(row)
    return header, rows


METHOD_ROWS = (  # the method rows (Scale.methods / labels / policy), in this order
    ("cem", "CEM"),
    ("ilqr", "iLQR"),
    ("cem_ilqr", "CEM+iLQR"),
    ("labels", "CEM+iLQR on labels (success model, box corners)"),
    ("policy", "learned policy (train-policy per draw)"),
)


def method_table(v: dict) -> tuple[list[str], list[list[str]]] | None:
    """Header and rows of one variant's method comparison at the method rows' evidence size,
    with the grid's default-method cell (CEM+iLQR) as the first row; None without rows."""
    methods = v.get("methods")
    if not methods:
        return None
    n = str(next(iter(methods.values()))["rollouts"])
    default = PlannerConfig().method
    rows = []
    grid = v.get("gp", {}).get("matching", {}).get(n)
    if grid and default not in methods:
        label = dict(METHOD_ROWS).get(default, default)
        rows.append(
            [f"{label} (the grid's default)", _cell_text(grid), f"{grid['plan_ms_p95']:.1f}"]
        )
    for key, label in METHOD_ROWS:
        if key in methods:
            m = methods[key]
            rows.append([label, _cell_text(m), f"{m['plan_ms_p95']:.1f}"])
    header = [f"method, {n} matching rollouts", "return (successes)", "plan ms p95"]
    return header, rows


def _method_notes(v: dict, meta: dict) -> list[str]:
    """Where the variant's labels and policy rows came from (nothing for other variants)."""
    notes = []
    methods = v.get("methods") or {}
    success = meta.get("success_model")
    if success and "labels" in methods:
        held = success.get("held_out") or {}
        auc = f", held-out AUC {held['auc']:.3f}" if "auc" in held else ""
        notes.append(
            f"labels row: success model fitted by `{success['command']}` to "
            f"{success['labels']['solved']} solved / {success['labels']['failed']} failed "
            f"labelled frames{auc}"
        )
    policies = meta.get("policies") or []
    seconds = [p["train_seconds"] for p in policies if p.get("train_seconds")]
    if seconds and "policy" in methods:
        notes.append(
            f"policy row: {len(policies)} policies learned in imagination, "
            f"{sum(seconds) / len(seconds):.0f} s each (one thread); a policy does not adapt "
            "to an evidence swap until learned again"
        )
    return notes


def _gap_line(v: dict) -> str:
    """How far the GP with matching evidence at the largest evidence size is from each
    perfect-model yardstick, in percent of the yardstick's return."""
    series = v.get("gp", {}).get("matching") or {}
    if not series:
        return ""
    n = max(series, key=int)
    gp = series[n]["mean"]
    gaps = []
    for key, name in (("perfect_paper", "the paper CEM"), ("perfect_fast", "the live CEM")):
        if key in v and v[key]["mean"]:
            gap = 100 * (v[key]["mean"] - gp) / abs(v[key]["mean"])
            gaps.append(f"{abs(gap):.1f} % {'worse' if gap > 0 else 'better'} than {name}")
    if not gaps:
        return ""
    return f"GP with {n} matching rollouts against the perfect model: " + ", ".join(gaps)


def _yardstick_lines(v: dict) -> list[str]:
    lines = [f"{label}: {_cell_text(v[key])}" for key, label in YARDSTICKS if key in v]
    gap = _gap_line(v)
    return lines + ([gap] if gap else [])


def _winner_line(variant: str, numbers: dict) -> str:
    winners = numbers["winners"].get(variant)
    if not winners:
        return ""
    parts = [
        f"N={n}: {w.upper() if w == 'gp' else w}"
        for n, w in sorted(winners.items(), key=lambda kv: int(kv[0]))
    ]
    return "higher mean return with matching evidence, GP vs neural: " + ", ".join(parts)


def markdown(numbers: dict, figures: dict, meta: dict) -> str:
    scale = meta["scale"]
    lines = [
        "# DLGPD report",
        "",
        f"Generated {meta['generated']} by `{meta['command']}` in {meta['seconds'] / 60:.1f} min "
        f"({meta['cells_computed']} cells computed, the rest from the cache).",
        "",
        f"Model `{meta['model']}` (checkpoint {meta['checkpoint_id']}), scale **{scale['name']}**: "
        f"{scale['draws']} evidence draw(s) x {scale['seeds']} start seed(s) per cell, "
        f"{scale['steps']} steps per trial. Trials run offline in the ROS-free env with the live "
        "planner's settings (CEM+iLQR within the 35 ms budget, sparse posterior; one thread per "
        "process); the neural baseline plans with the same CEM at the same budget.",
        "",
    ]
    for variant, v in numbers["summary"].items():
        header, rows = variant_table(variant, v, tuple(scale["sizes"]))
        lines += [f"## {variant}", "", *_md_table(header, rows)]
        methods = method_table(v)
        if methods:
            lines += ["", *_md_table(*methods)]
        lines += [""] + [f"- {t}" for t in _yardstick_lines(v)]
        lines += [f"- {t}" for t in _method_notes(v, meta)]
        winner = _winner_line(variant, numbers)
        if winner:
            lines += [f"- {winner}"]
        lines.append("")
    lines += ["## Figures", ""]
    for name in ("returns", "success", "latent", "timing"):
        lines.append(f"![{name}]({figures[name]})")
    for variant, anim in figures.get("animations", {}).items():
        lines.append(
            f"![trial {variant}]({anim['path']}) one trial, {variant}, matching evidence "
            f"({anim['rollouts']} rollouts): return {anim['return']:.1f}, success "
            f"{anim['success']}"
        )
    lines += ["", "## Versions", ""]
    lines += [f"- {k}: {v}" for k, v in meta["versions"].items()]
    lines += ["", "## Commands (one per cell)", "", "```"]
    lines += [f"{cmd}" for cmd in meta["commands"].values()]
    lines += ["```", ""]
    return "\n".join(lines)


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    """A Markdown table's lines (the twin of ``_html_table``)."""
    return [
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
        *("| " + " | ".join(r) + " |" for r in rows),
    ]


def _html_table(header: list[str], rows: list[list[str]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


STYLE = """
body { font-family: sans-serif; max-width: 1200px; margin: 1em auto; padding: 0 1em; }
table { border-collapse: collapse; margin: 0.5em 0; font-size: 0.9em; }
td, th { border: 1px solid #bbb; padding: 3px 8px; text-align: right; }
th { background: #eee; }
img { max-width: 100%; }
code, pre { background: #f4f4f4; }
pre { overflow-x: auto; font-size: 0.8em; }
"""


def page(numbers: dict, figures: dict, meta: dict) -> str:
    scale = meta["scale"]
    e = html.escape
    parts = [
        "<!doctype html><html lang='en'><head><meta charset='utf-8'>",
        "<title>DLGPD report</title>",
        f"<style>{STYLE}</style></head><body>",
        "<h1>DLGPD report</h1>",
        f"<p>Generated {e(meta['generated'])} by <code>{e(meta['command'])}</code> in "
        f"{meta['seconds'] / 60:.1f} min ({meta['cells_computed']} cells computed, the rest "
        "from the cache).</p>",
        f"<p>Model <code>{e(meta['model'])}</code> (checkpoint {e(meta['checkpoint_id'])}), "
        f"scale <b>{e(scale['name'])}</b>: {scale['draws']} evidence draw(s) x {scale['seeds']} "
        f"start seed(s) per cell, {scale['steps']} steps per trial. Trials run offline in the "
        "ROS-free env with the live planner's settings (CEM+iLQR within the 35 ms budget, "
        "sparse posterior; one thread per process); the neural baseline plans with the same CEM "
        "at the same budget. Cells: mean return ± std over trials (successes / trials).</p>",
    ]
    for variant, v in numbers["summary"].items():
        header, rows = variant_table(variant, v, tuple(scale["sizes"]))
        parts.append(f"<h2>{e(variant)}</h2>")
        parts.append(_html_table(header, rows))
        methods = method_table(v)
        if methods:
            parts.append(_html_table(*methods))
        items = _yardstick_lines(v) + _method_notes(v, meta)
        winner = _winner_line(variant, numbers)
        if winner:
            items.append(winner)
        parts.append("<ul>" + "".join(f"<li>{e(t)}</li>" for t in items) + "</ul>")
    parts.append("<h2>Figures</h2>")
    captions = {
        "returns": "(a, d) Return vs evidence rollouts; dotted: perfect-model CEM at the live "
        "and the paper's settings, and hanging still.",
        "success": "(b) Success ratio per cell.",
        "latent": "(c) The latent space (encoder means of the standard pool), coloured by the "
        "true angle and velocity.",
        "timing": "(e) Plan time per step and adaptation time vs evidence size.",
    }
    for name, caption in captions.items():
        parts.append(
            f"<figure><img src='{e(figures[name])}' alt='{e(name)}'>"
            f"<figcaption>{e(caption)}</figcaption></figure>"
        )
    for variant, anim in figures.get("animations", {}).items():
        parts.append(
            f"<figure><img src='{e(anim['path'])}' alt='trial {e(variant)}'><figcaption>(f) "
            f"One offline trial, {e(variant)}, matching evidence ({anim['rollouts']} rollouts, "
            f"draw 0, start seed 0): camera frame, then the decoder's images of the planned "
            f"future; return {anim['return']:.1f}, success {anim['success']}.</figcaption>"
            "</figure>"
        )
    parts.append("<h2>Versions</h2><ul>")
    parts += [f"<li>{e(k)}: {e(str(v))}</li>" for k, v in meta["versions"].items()]
    parts.append("</ul><h2>Commands</h2><details><summary>one per cell</summary><pre>")
    parts += [e(cmd) + "\n" for cmd in meta["commands"].values()]
    parts.append("</pre></details></body></html>")
    return "\n".join(parts)


def write(out: Path, numbers: dict, figures: dict, meta: dict) -> dict:
    meta = meta | {"generated": time.strftime("%Y-%m-%d %H:%M:%S %Z")}
    paths = {"html": out / "index.html", "md": out / "report.md", "json": out / "report.json"}
    paths["html"].write_text(page(numbers, figures, meta))
    paths["md"].write_text(markdown(numbers, figures, meta))
    paths["json"].write_text(json.dumps({"meta": meta, "figures": figures, **numbers}, indent=1))
    return paths
