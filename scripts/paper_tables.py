#!/usr/bin/env python
"""Print (and optionally write) the paper's benchmark tables with genls results beside them.

    python scripts/paper_tables.py results/*.json [--markdown tables.md] [--json tables.json] [--csv tables.csv]

Each input is the stdout of one ``genls eval ... --json`` run (one scene, LERF-OVS or 3D-OVS);
the scene name is the document's ``scene`` (``genls eval --name``), else the file stem. Each
table ends with two rows: ``mean`` (of the per-scene scores, as the papers' tables) and
``pooled`` (over all queries of all scenes).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from genls_cli.errors import GenlsError  # noqa: E402
from genls_cli.evaluation.paper import aggregate, load_results, render_markdown, write_csv  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", nargs="+", type=Path, help="genls eval --json outputs, one per scene")
    ap.add_argument("--markdown", type=Path, help="also write the tables as Markdown here")
    ap.add_argument("--json", type=Path, help="also write the table rows as JSON here")
    ap.add_argument("--csv", type=Path, help="also write the table rows as CSV here")
    args = ap.parse_args(argv)
    try:
        agg = aggregate(load_results(args.results))
    except GenlsError as e:
        sys.stderr.write(f"paper_tables: error: {e}\n")
        return 2
    text = render_markdown(agg)
    sys.stdout.write(text + "\n")
    if args.markdown:
        args.markdown.write_text(text + "\n")
    if args.json:
        args.json.write_text(json.dumps(agg, indent=1) + "\n")
    if args.csv:
        write_csv(agg, args.csv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
