"""The evaluation statistics, once: the paper reports p_hat as mean ± std (population, numpy's
default), median and quartiles over the pooled episodes (5 seeds x 20 episodes in Table I)."""

from __future__ import annotations

import numpy as np


def describe(values) -> dict:
    """mean, std, median, q25, q75 and n of the pooled ``values`` (any shape; flattened)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        raise ValueError("no p_hat values to summarise")
    q25, med, q75 = np.percentile(v, [25, 50, 75])
    return {"mean": float(v.mean()), "std": float(v.std()), "median": float(med), "q25": float(q25),
            "q75": float(q75), "n": int(v.size)}
