"""The graph configurations shipped with dlgpd_bringup."""

from __future__ import annotations

from pathlib import Path

GRAPH_DIR = Path(__file__).resolve().parent / "graphs"


def graph_path(name_or_path: str) -> Path:
    """A shipped graph by name ("explore") or any YAML path."""
    candidate = Path(name_or_path)
    if candidate.suffix in (".yaml", ".yml") and candidate.exists():
        return candidate
    shipped = GRAPH_DIR / f"{name_or_path}.yaml"
    if shipped.exists():
        return shipped
    names = sorted(p.stem for p in GRAPH_DIR.glob("*.yaml"))
    raise ValueError(f"graph {name_or_path!r} is neither a YAML file nor one of {names}")
