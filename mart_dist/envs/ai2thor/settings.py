"""The AI2-THOR Controller's settings, as ``ThorEnv`` takes them (no ai2thor import)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from ...strict import Strict


class ThorSettings(Strict):
    """What ``ThorEnv`` passes to ``ai2thor.controller.Controller``, plus its success rule."""

    width: int = Field(300, ge=64)
    height: int = Field(300, ge=64)
    grid_size: float = Field(0.25, gt=0)
    rotate_step_degrees: int = Field(90, gt=0, le=180)
    visibility_distance: float = Field(1.5, gt=0)
    field_of_view: float = Field(90, gt=0, lt=180)
    snap_to_grid: bool = True
    platform: Literal["CloudRendering", "Linux64"] = "CloudRendering"  # Linux64 needs an X display
    x_display: str | None = None
    commit_id: str | None = None
    local_executable_path: str | None = None
    nav_distance: float = Field(1.0, gt=0)  # navigation success: visible within this many metres
    start_timeout_s: float = Field(300.0, gt=0)  # Unity's start (the first reset); steps have faults.step_timeout_s
