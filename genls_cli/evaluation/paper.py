"""The paper's benchmark numbers and the side-by-side tables of genls results against them.

Numbers (percent) from the Gen-LangSplat paper, (its tables of LERF-OVS and 3D-OVS results).
The paper reports 3D-OVS per scene for LangSplat only; for Gen-LangSplat only the mean (93.3).

``aggregate(docs)`` takes the JSON documents of ``genls eval --json`` (one per scene, each with
its ``scene`` name and ``protocol``) and returns the rows of both tables; ``render_markdown``
prints them, ``write_csv`` writes them. ``python scripts/paper_tables.py RESULT.json ...`` is the
command-line front.

Two summaries over scenes, because published tables mix them: ``mean`` is the mean of the
per-scene scores (each scene's score being the mean over its own queries), as the Gen-LangSplat
and LangSplat tables are; ``pooled`` is the score over all queries of all scenes together, so a
scene with more queries weighs more (LangSplatV2's LERF-OVS localization 84.1 is pooled; the
mean of its per-scene cells is 86.4). The paper columns have no pooled value: the papers do not
give per-scene query counts.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

from genls_cli.errors import GenlsError

LERF_SCENES = ("ramen", "figurines", "teatime", "waldo_kitchen")
OVS_SCENES = ("bed", "bench", "room", "sofa", "lawn")

PAPER = {
    "lerf": {
        "localization": {
            "LangSplat": {"ramen": 73.2, "figurines": 80.4, "teatime": 88.1, "waldo_kitchen": 95.5, "mean": 84.3},
            "Gen-LangSplat": {"ramen": 72.8, "figurines": 80.7, "teatime": 88.9, "waldo_kitchen": 95.1, "mean": 84.4},
        },
        "iou": {
            "LangSplat": {"ramen": 51.2, "figurines": 44.7, "teatime": 65.1, "waldo_kitchen": 44.5, "mean": 51.4},
            "Gen-LangSplat": {"ramen": 50.9, "figurines": 45.3, "teatime": 65.8, "waldo_kitchen": 44.3, "mean": 51.6},
        },
    },
    "3dovs": {
        "miou": {
            "LangSplat": {"bed": 92.5, "bench": 94.2, "room": 94.1, "sofa": 90.0, "lawn": 96.1, "mean": 93.4},
            "Gen-LangSplat": {"mean": 93.3},
        },
    },
}

METRICS = {"lerf": ("localization", "iou"), "3dovs": ("miou",)}
# the summary field that counts the queries (pairs) each metric is a mean over
COUNTS = {"localization": "pairs", "iou": "iou_pairs", "miou": "pairs"}
SCENES = {"lerf": LERF_SCENES, "3dovs": OVS_SCENES}
TITLES = {"localization": "LERF-OVS localization accuracy (%)", "iou": "LERF-OVS mIoU (%)", "miou": "3D-OVS mIoU (%)"}


def load_results(paths: Iterable[str | Path]) -> list[dict]:
    docs = []
    for p in paths:
        p = Path(p)
        try:
            doc = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise GenlsError(f"{p}: unreadable eval result ({e})") from None
        if not isinstance(doc, dict) or doc.get("protocol") not in METRICS or "summary" not in doc:
            raise GenlsError(f"{p}: not a `genls eval --json` result (no protocol/summary)")
        doc.setdefault("scene", p.stem)
        docs.append(doc)
    return docs


def _pct(v) -> float | None:
    return None if v is None else 100.0 * float(v)


def _count(summary: dict, metric: str) -> int | None:
    n = summary.get(COUNTS[metric])
    return None if n is None else int(n)


def aggregate(docs: Iterable[dict]) -> dict:
    """{protocol: {"tables": {metric: [scene rows..., mean row, pooled row]}, ...}}; each row
    {"scene", "queries", "genls", "LangSplat", "Gen-LangSplat"}.

    Scenes follow the paper's order, then any others alphabetically. The genls mean is over the
    scenes present (the mean of their scores); the pooled row is over all their queries (see the
    module docstring; None when a result does not count its queries). ``"complete"`` says whether
    all of the paper's scenes are there, so a partial mean is never mistaken for the paper's. A
    scene evaluated twice is an error."""
    by_proto: dict[str, dict[str, dict]] = {}
    for doc in docs:
        proto, scene = doc["protocol"], str(doc["scene"])
        seen = by_proto.setdefault(proto, {})
        if scene in seen:
            raise GenlsError(f"scene {scene!r} appears twice in the {proto} results")
        seen[scene] = doc["summary"]
    out: dict = {}
    for proto, scenes in by_proto.items():
        order = [s for s in SCENES[proto] if s in scenes] + sorted(s for s in scenes if s not in SCENES[proto])
        tables = {}
        for metric in METRICS[proto]:
            paper = PAPER[proto][metric]
            rows = []
            for s in order:
                rows.append(
                    {
                        "scene": s,
                        "queries": _count(scenes[s], metric),
                        "genls": _pct(scenes[s].get(metric)),
                        **{m: paper[m].get(s) for m in paper},
                    }
                )
            scored = [r for r in rows if r["genls"] is not None]
            vals = [r["genls"] for r in scored]
            total = sum(r["queries"] for r in scored) if all(r["queries"] is not None for r in scored) else None
            pooled = (sum(r["genls"] * r["queries"] for r in scored) / total) if total else None
            rows.append(
                {
                    "scene": "mean",
                    "queries": total,
                    "genls": sum(vals) / len(vals) if vals else None,
                    **{m: paper[m].get("mean") for m in paper},
                }
            )
            rows.append({"scene": "pooled", "queries": total, "genls": pooled, **{m: None for m in paper}})
            tables[metric] = rows
        out[proto] = {
            "tables": tables,
            "complete": all(s in scenes for s in SCENES[proto]),
            "missing": [s for s in SCENES[proto] if s not in scenes],
        }
    return out


def _cell(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def render_markdown(agg: dict) -> str:
    lines = []
    for proto in ("lerf", "3dovs"):
        if proto not in agg:
            continue
        for metric, rows in agg[proto]["tables"].items():
            methods = [k for k in rows[0] if k not in ("scene", "queries", "genls")]
            lines.append(f"### {TITLES[metric]}")
            lines.append("")
            lines.append("| scene | genls | " + " | ".join(f"paper {m}" for m in methods) + " |")
            lines.append("| --- | ---: | " + " | ".join("---:" for _ in methods) + " |")
            for r in rows:
                name = (
                    r["scene"] if r["scene"] != "pooled" or r["queries"] is None else f"pooled ({r['queries']} queries)"
                )
                lines.append(f"| {name} | {_cell(r['genls'])} | " + " | ".join(_cell(r[m]) for m in methods) + " |")
            lines.append("")
            lines.append(
                "mean: of the per-scene scores (as the papers' tables); pooled: over all queries of all scenes"
            )
            if agg[proto]["missing"]:
                lines.append(f"genls mean over the scenes present; missing: {', '.join(agg[proto]['missing'])}")
            lines.append("")
    return "\n".join(lines)


def write_csv(agg: dict, path: str | Path) -> None:
    """One row per (protocol, metric, scene), the mean and pooled rows included."""
    import csv
    import io

    from genls_cli.formats.atomic import write_text_atomic

    fields = ["protocol", "metric", "scene", "queries", "genls", "LangSplat", "Gen-LangSplat"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for proto, part in agg.items():
        for metric, rows in part["tables"].items():
            for r in rows:
                w.writerow(
                    {
                        k: "" if v is None else (round(v, 4) if isinstance(v, float) else v)
                        for k, v in {"protocol": proto, "metric": metric, **r}.items()
                    }
                )
    write_text_atomic(path, buf.getvalue())
