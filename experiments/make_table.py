"""The paper's Table I from sweep results: mean ± std, 25th percentile, median and 75th percentile of
p_hat(H) over seeds x final-evaluation episodes, per environment setting and method, with the
paper's published numbers beside ours.

    python experiments/make_table.py runs/sweep_straighten_rope_state runs/sweep_straighten_rope_image
    python experiments/make_table.py runs/ --paper --out experiments/results/table1   # the whole Table I

Inputs: results.json files, folders holding them (searched recursively), or JSON lists of evaluation
records. Writes <out>.md and <out>.csv when --out is given; prints the Markdown either way.
"""

from __future__ import annotations

import argparse
import os
import sys


def main(argv: list[str] | None = None) -> str:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("inputs", nargs="+", help="results.json files, folders or JSON lists of evaluation records")
    p.add_argument("--paper", action="store_true", help="also list the paper's entries we have no results for")
    p.add_argument("--out", default=None, help="output path without extension (writes .md and .csv)")
    args = p.parse_args(argv)
    from dmfd_jax.sweeps.table import load_records, table_rows, to_csv, to_markdown

    try:
        rows = table_rows(load_records(args.inputs), include_paper_only=args.paper)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    md = to_markdown(rows)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out + ".md", "w") as f:
            f.write(md)
        with open(args.out + ".csv", "w") as f:
            f.write(to_csv(rows))
    print(md, end="")
    return md


if __name__ == "__main__":
    main()
