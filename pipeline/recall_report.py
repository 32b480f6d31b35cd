"""Terminal tables of an evaluation's recall split by heading against the map (evaluate, demo)."""
from __future__ import annotations

HEADING_HEADERS = ["protocol", "heading vs map", "evaluable", "R@1", "R@1 per image", "heading ok", "heading ok per image"]


def pct(v) -> str:
    """0.935 -> '93.5%', None -> '-'."""
    return "-" if v is None else f"{100 * v:.1f}%"


def heading_rows(metrics: dict) -> tuple[list[list], list[str]]:
    """Rows of the heading table (all queries, then same direction / opposite / crossing) and notes."""
    rows, notes = [], []
    image = metrics.get("image_only", {})
    for proto, r in metrics["protocols"].items():
        h = r.get("heading", {})
        hi = image.get(proto, {}).get("heading", {})
        if "note" in h:
            notes.append(f"{proto}: {h['note']}")
        if "splits" not in h:
            continue
        rows.append([proto, "all", r["evaluable"], pct(r["recall@1"]), pct(image.get(proto, {}).get("recall@1")),
                     pct(h.get("heading_correct")), pct(hi.get("heading_correct"))])
        for name, s in h["splits"].items():
            si = hi.get("splits", {}).get(name, {})
            rows.append([proto, name, s["evaluable"], pct(s["recall@1"]), pct(si.get("recall@1")),
                         pct(s.get("heading_correct")), pct(si.get("heading_correct"))])
    return rows, notes


def summary_row(label: str, metrics: dict) -> list:
    """One line per evaluated drive for the demo's side-by-side table."""
    proto, r = next(iter(metrics["protocols"].items()))
    img = metrics.get("image_only", {}).get(proto, {})
    h = r.get("heading", {})
    window = metrics.get("sequence_window", 0)
    return [label, r["evaluable"], pct(r["recall@1"]), pct(img.get("recall@1")), pct(h.get("heading_correct")),
            window or "-"]


SUMMARY_HEADERS = ["query drive", "evaluable", "R@1 smoothed", "R@1 per image", "heading ok", "window (frames)"]
