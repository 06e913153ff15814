"""The fuzz run in short (issue 16 acceptance): 1e3 env steps per task of random, +-1e6, NaN/inf and
table-diving actions, on coarse cloths (12 x 12) so CI stays fast; nothing non-finite, nothing below
the floor, nothing inside a box, speeds within the clamp. experiments/fuzz.py runs the full count."""

from __future__ import annotations

import pytest
from helpers import load_script

_fuzz = load_script("fuzz")
COUNTS, TASKS, fuzz_task = _fuzz.COUNTS, _fuzz.TASKS, _fuzz.fuzz_task


@pytest.mark.parametrize("name", TASKS)
def test_fuzz_short(name, tmp_path_factory):
    rec = fuzz_task(name, 1000, 40, resolution=12, bank_size=4, chunk_steps=25,
                    cache_dir=tmp_path_factory.getbasetemp() / "fuzz_banks")
    assert rec["env_steps"] == 1000
    assert {k: rec[k] for k in COUNTS} == {k: 0 for k in COUNTS}, rec
    assert rec["max_speed"] <= rec["max_speed_clamp"] * (1 + 1e-5), rec
