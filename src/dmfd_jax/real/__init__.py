"""From a real camera and arm to the simulator's observation and action spaces (paper section V).

* :func:`preprocess` (``preprocess.py``): camera frame -> the task's 32 x 32 observation
  (crop, cloth segmentation in NumPy (``segment.py``) on the renderer's sample grid, the
  simulator's palette (``palette.py``)).
* :class:`Workspace` (``workspace.py``): picker actions in the simulator frame <-> end-effector
  targets in a robot frame (similarity transform, bounds, gripper flag), a dry-run printer.
* ``region.py``: projecting the workspace into the image (the calibrated table outline).
* ``photo.py``: synthetic photographs of simulator states (domain randomisation, tests).
* ``frames.py`` / ``commands.py``: frame sources (a folder, an OpenCV camera) and command sinks.
"""

from __future__ import annotations

from .palette import Palette, flat_palette, task_palette
from .preprocess import Calibration, calibrate_background, cloth_fraction, crop, preprocess
from .region import project, table_region
from .segment import cloth_mask, otsu_threshold, rgb_to_lab
from .workspace import Command, Workspace, action_for, command, fit_workspace, format_command, workspace_from_yaw

__all__ = ["preprocess", "Calibration", "cloth_fraction", "calibrate_background", "crop",
           "Palette", "flat_palette", "task_palette", "project", "table_region", "cloth_mask",
           "otsu_threshold", "rgb_to_lab", "Workspace", "Command", "command", "action_for", "format_command",
           "fit_workspace", "workspace_from_yaw"]
