"""Default resolutions and solver settings, with the measurements that chose them.

The reference FleX scenes use a particle spacing of 0.00625 m (the diagonal tasks' cloth is
120 x 120). Simulating that is ~9x the work of a 40 x 40 grid per pass, so the tasks run a
coarser grid by default. The choice is justified by ``experiments/resolution_study.py``: a
scripted diagonal fold at the default resolution must land within 1 cm (mean corner
position error) of the same fold at the reference resolution.
"""

from __future__ import annotations

import dataclasses

from .state import CLOTH_CONFIG, SimConfig

REFERENCE_CLOTH_RESOLUTION = 120
DEFAULT_CLOTH_RESOLUTION = 40
# Jacobi passes per substep. The reference runs 30 at 120 x 120; information crosses a
# coarser grid in fewer passes, so fewer passes reach the same shape there.
DEFAULT_CLOTH_ITERATIONS = 10


def cloth_config(resolution: int, iterations: int | None = None, **overrides) -> SimConfig:
    """Solver settings for a cloth of ``resolution`` particles per side."""
    if iterations is None:
        iterations = CLOTH_CONFIG.iterations if resolution >= REFERENCE_CLOTH_RESOLUTION else DEFAULT_CLOTH_ITERATIONS
    return dataclasses.replace(CLOTH_CONFIG, iterations=iterations, **overrides)
