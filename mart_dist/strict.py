"""The base of every typed config and spec: unknown keys are errors, values are immutable."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict

# ``Field(..., json_schema_extra=JUDGES_ONLY)``: a setting that judges a job's outputs (a limit,
# a threshold) but does not shape them, so changing it leaves the outputs' identity as it was
JUDGES_ONLY = {"identity": False}


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def identity_dump(model: BaseModel) -> dict:
    """``model.model_dump(mode="json")`` without the fields marked :data:`JUDGES_ONLY`, at any depth:
    what names a step's or an episode's outputs."""
    return _shaping(model, model.model_dump(mode="json"))


def _shaping(value: Any, dumped: Any) -> Any:
    if isinstance(value, BaseModel):
        fields = type(value).model_fields
        return {
            k: _shaping(getattr(value, k), v)
            for k, v in dumped.items()
            if k not in fields or (fields[k].json_schema_extra or {}) != JUDGES_ONLY
        }
    if isinstance(value, (list, tuple)) and isinstance(dumped, list):
        return [_shaping(a, b) for a, b in zip(value, dumped)]
    if isinstance(value, dict) and isinstance(dumped, dict):
        return {k: _shaping(value.get(k), v) for k, v in dumped.items()}
    return dumped
