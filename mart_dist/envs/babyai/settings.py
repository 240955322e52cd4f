"""Settings of the embedded BabyAI benchmark (no simulator import: job configs compose them)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from ...strict import Strict


class FamilyWeights(Strict):
    """Relative frequency of each task family in the generated benchmark."""

    goto: float = Field(2.0, ge=0)  # go to an object
    pickup: float = Field(1.0, ge=0)  # pick an object up
    open: float = Field(0.5, ge=0)  # open a door
    put_next: float = Field(1.0, ge=0)  # put an object next to another
    sequence: float = Field(1.0, ge=0)  # two sub-tasks in a row

    @model_validator(mode="after")
    def _some_positive(self) -> FamilyWeights:
        if sum(self.model_dump().values()) <= 0:
            raise ValueError("at least one family weight must be positive")
        return self


class BenchmarkConfig(Strict):
    """The embedded BabyAI benchmark: scenes, tasks and splits, all derived from ``seed``."""

    seed: int = 0  # every scene, task and split derives from it
    train_scenes: int = Field(50, ge=1, le=100_000)  # scenes whose tasks train the retriever (and give the train memory)
    test_scenes: int = Field(40, ge=1, le=100_000)  # unseen scenes: the evaluation's tasks and memory
    tasks_per_scene: int = Field(4, ge=1, le=64)  # tasks per scene (each with its own expert trajectory)
    num_rows: int = Field(3, ge=1, le=4)  # rooms per column of the grid
    num_cols: int = Field(3, ge=1, le=4)  # rooms per row of the grid
    room_size: int = Field(5, ge=5, le=10)  # cells per room side, walls included
    objects_per_scene: int = Field(12, ge=2, le=64)  # balls, boxes and keys placed in a scene
    p_other_room: float = Field(0.75, ge=0, le=1)  # chance that a sub-task's target is outside the start room
    families: FamilyWeights = FamilyWeights()  # how often each task family is drawn
    tile_size: int = Field(8, ge=4, le=64)  # pixels per grid cell in rendered images
    view_size: int = Field(7, ge=3, le=11)  # the agent sees view_size x view_size cells ahead

    @model_validator(mode="after")
    def _odd_view(self) -> BenchmarkConfig:
        if self.view_size % 2 == 0:
            raise ValueError(f"view_size must be odd (minigrid's egocentric view), got {self.view_size}")
        return self

    # panorama: o_1 shows the start room from four headings; egocentric: one view
    first_observation: Literal["panorama", "egocentric"] = "panorama"
    # homes with a visual identity (the default): each room's floor has a colour
    # fixed by the scene seed, as AI2-THOR homes differ in their floors and walls; false: the grey
    # BabyAI rooms, alike across scenes (jobs/pipeline_grey.yaml). A benchmark change, not a
    # method change: every method, RAP included, sees the same renders
    room_colours: bool = True
