"""The AI2-THOR Controller's settings, as ``ThorEnv`` takes them (no ai2thor import)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from ...strict import Strict


class ThorSettings(Strict):
    """What ``ThorEnv`` passes to ``ai2thor.controller.Controller``, plus its success rule."""

    width: int = Field(300, ge=64)  # image width in pixels
    height: int = Field(300, ge=64)  # image height in pixels
    grid_size: float = Field(0.25, gt=0)  # metres per MoveAhead
    rotate_step_degrees: int = Field(90, gt=0, le=180)  # degrees per RotateLeft / RotateRight without a number
    visibility_distance: float = Field(1.5, gt=0)  # metres within which objects count as visible
    field_of_view: float = Field(90, gt=0, lt=180)  # camera field of view in degrees
    snap_to_grid: bool = True  # keep the agent on grid positions
    platform: Literal["CloudRendering", "Linux64"] = "CloudRendering"  # Linux64 needs an X display
    x_display: str | None = None  # the X display for platform Linux64
    commit_id: str | None = None  # the AI2-THOR build to use (default: the package's)
    local_executable_path: str | None = None  # an unpacked Unity build on this machine (no download)
    nav_distance: float = Field(1.0, gt=0)  # navigation success: visible within this many metres
    start_timeout_s: float = Field(300.0, gt=0)  # Unity's start (the first reset); steps have faults.step_timeout_s
