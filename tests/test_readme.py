"""The README's result tables are exactly what experiments/results_tables.py makes of the committed JSON."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_readme_tables_match_results():
    spec = importlib.util.spec_from_file_location("results_tables", ROOT / "experiments" / "results_tables.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    text = (ROOT / "README.md").read_text()
    assert mod.MARK.search(text), "README.md has no generated table"
    assert mod.render_readme(text) == text, "README tables differ from experiments/results: run " \
                                            "python experiments/results_tables.py --write"
