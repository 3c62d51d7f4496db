"""How one scene's eval result is shown: a paper-style table on stderr, and a CSV of every pair."""

from __future__ import annotations

import csv
import io
from pathlib import Path

from genls_cli.evaluation.paper import PAPER
from genls_cli.formats.atomic import write_text_atomic

CSV_FIELDS = {
    "lerf": [
        "scene",
        "frame",
        "camera",
        "label",
        "hit",
        "loc_level",
        "loc_score",
        "argmax_pixels",
        "point",
        "boxes",
        "iou",
        "iou_level",
    ],
    "3dovs": ["scene", "frame", "camera", "label", "iou", "level", "threshold", "stable_run"],
}


def _pct(v) -> str:
    return "-" if v is None else f"{100.0 * v:.1f}"


def summary_table(doc: dict):
    """A rich Table: the scene's scores beside the paper's for a scene of the same name."""
    from rich.table import Table

    s, scene, proto = doc["summary"], doc.get("scene", "scene"), doc["protocol"]
    if proto == "lerf":
        table = Table(title="LERF-OVS", title_justify="left")
        for col in ("scene", "frames", "pairs", "localization (%)", "IoU (%)", "skipped"):
            table.add_column(col, justify="left" if col == "scene" else "right")
        table.add_row(
            scene,
            str(s["frames"]),
            str(s["pairs"]),
            f"{_pct(s['localization'])} ({s['hits']}/{s['pairs']})",
            _pct(s["iou"]),
            str(s["skipped"]),
        )
        loc, iou = PAPER["lerf"]["localization"], PAPER["lerf"]["iou"]
        for method in ("Gen-LangSplat", "LangSplat"):
            key = scene if scene in loc[method] else None
            if key:
                table.add_row(f"  paper {method}", "", "", f"{loc[method][key]:.1f}", f"{iou[method][key]:.1f}", "")
        return table
    table = Table(title="3D-OVS", title_justify="left")
    for col in ("scene", "views", "pairs", "mIoU (%)", "skipped"):
        table.add_column(col, justify="left" if col == "scene" else "right")
    table.add_row(scene, str(s["frames"]), str(s["pairs"]), _pct(s["miou"]), str(s["skipped"]))
    for method, values in PAPER["3dovs"]["miou"].items():
        if scene in values:
            table.add_row(f"  paper {method}", "", "", f"{values[scene]:.1f}", "")
    return table


def skipped_lines(doc: dict, limit: int = 10) -> list[str]:
    """One stderr line per skipped pair: every unscorable label (a data error to fix), then the
    first ``limit`` other skips and a count of the rest (all of them are in the JSON)."""

    def line(s: dict) -> str:
        where = s.get("file") or s["frame"]
        return f"skipped: {where}{': ' + s['label'] if s['label'] else ''}: {s['reason']}"

    bad = [s for s in doc["skipped"] if s["reason"].startswith("unscorable label")]
    rest = [s for s in doc["skipped"] if not s["reason"].startswith("unscorable label")]
    lines = [line(s) for s in bad] + [line(s) for s in rest[:limit]]
    if len(rest) > limit:
        lines.append(f"skipped: … and {len(rest) - limit} more (see --json)")
    return lines


def write_csv(doc: dict, path: str | Path) -> None:
    fields = CSV_FIELDS[doc["protocol"]]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for row in doc["pairs"]:
        r = {"scene": doc.get("scene", ""), **row}
        if isinstance(r.get("point"), list):
            r["point"] = f"{r['point'][0]} {r['point'][1]}"
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in fields})
    write_text_atomic(path, buf.getvalue())
