"""The configuration reference, generated from the pydantic models so it cannot drift.

Each field's meaning is the comment its model's source gives it (on the field's line, or the
comment lines right above it), a nested model's is its docstring; types and defaults come from
the model itself. ``mart config <job>`` prints one job's table; ``docs/configuration.md`` holds
every job's (``tests/test_docs.py`` checks that it is current).
"""

from __future__ import annotations

import inspect
import json
import re
import typing
from functools import cache
from pathlib import Path

from pydantic import BaseModel
from pydantic_core import PydanticUndefined

# the pipeline's stage sections take another job's fields (see that job's table)
SECTIONS = {"build_memory": "build-memory", "pretrain": "pretrain-retriever", "collect": "collect-preferences",
            "train": "train-retriever", "evaluate": "evaluate"}  # fmt: skip
_FIELD = re.compile(r"^(\s+)(\w+)\s*:\s*[^=]+?(?:=.*?)?(?:\s+#\s*(.*))?$")


@cache
def field_comments(cls: type[BaseModel]) -> dict[str, str]:
    """Field name -> the comment on its line, or the comment lines right above it."""
    out: dict[str, str] = {}
    for klass in reversed(cls.__mro__):  # a subclass's comment wins
        if not (isinstance(klass, type) and issubclass(klass, BaseModel)) or klass is BaseModel:
            continue
        try:
            lines = inspect.getsource(klass).splitlines()
        except (OSError, TypeError):
            continue
        above: list[str] = []
        for line in lines[1:]:
            stripped = line.strip()
            if stripped.startswith("#"):
                above.append(stripped.lstrip("# ").strip())
                continue
            m = _FIELD.match(line)
            if m and len(m.group(1)) == 4 and m.group(2) in klass.__annotations__:
                text = m.group(3) or " ".join(above)
                if text:
                    out[m.group(2)] = text
            above = []
    return out


def _type(annotation) -> str:
    text = str(annotation) if not isinstance(annotation, type) else annotation.__name__
    text = re.sub(r"typing\.|pathlib\.|<class '([\w.]+)'>", lambda m: m.group(1) or "", text)
    text = re.sub(r"\b[\w.]+\.(\w+)", r"\1", text).replace("NoneType", "None").replace("Literal", "one of ")
    return text.replace("PosixPath", "Path")


def _default(info) -> str:
    if info.default is PydanticUndefined and info.default_factory is None:
        return "required"
    value = info.default_factory() if info.default_factory is not None else info.default
    if isinstance(value, BaseModel):
        return "(section)"
    if isinstance(value, Path):
        return str(value)
    return json.dumps(value, default=str)


def _model_of(annotation) -> type[BaseModel] | None:
    for arg in (annotation, *typing.get_args(annotation)):
        if isinstance(arg, type) and issubclass(arg, BaseModel):
            return arg
    return None


def rows(cls: type[BaseModel], prefix: str = "") -> list[tuple[str, str, str, str]]:
    """(dotted field, type, default, meaning) for every field, nested sections flattened."""
    out = []
    comments = field_comments(cls)
    for name, info in cls.model_fields.items():
        key = prefix + name
        nested = _model_of(info.annotation)
        meaning = comments.get(name, "")
        if prefix == "" and name in SECTIONS and cls.__name__ == "PipelineConfig":
            meaning = (meaning + "; " if meaning else "") + f"the fields of `mart config {SECTIONS[name]}`, minus its paths"
        if nested is not None:
            doc = " ".join(inspect.cleandoc(nested.__doc__ or "").split("\n\n")[0].split())
            out.append((key, _type(info.annotation), _default(info), meaning or doc))
            out += rows(nested, key + ".")
        else:
            out.append((key, _type(info.annotation), _default(info), meaning))
    return out


def reference(job: str, cls: type[BaseModel], markdown: bool = False) -> str:
    doc = " ".join(inspect.cleandoc(cls.__doc__ or "").split())
    table = rows(cls)
    if markdown:
        cell = lambda s: s.replace("|", "\\|").replace("``", "`")  # noqa: E731
        lines = [f"## `{job}`", "", cell(doc), "", "| field | type | default | meaning |", "|---|---|---|---|"]
        lines += [f"| `{k}` | {cell(t)} | `{cell(d)}` | {cell(m)} |" for k, t, d, m in table]
        return "\n".join(lines)
    width = max(len(k) for k, *_ in table)
    lines = [f"{job}: {doc.replace('``', '')}", ""]
    for k, t, d, m in table:
        lines.append(f"  {k:<{width}}  {t}  = {d}" + (f"\n  {'':<{width}}    {m}" if m else ""))
    return "\n".join(lines)


def document(jobs: dict[str, type[BaseModel]]) -> str:
    """docs/configuration.md: every job's table."""
    head = ["# Configuration reference", "",
            "Generated from the pydantic models by `mart config all > docs/configuration.md` (do not edit",
            "by hand: `tests/test_docs.py` fails when this page and the models differ). Every field can be",
            "set on the command line: `mart <job> --config <file> key.sub=value`.", ""]  # fmt: skip
    return "\n".join(head + [reference(job, cls, markdown=True) + "\n" for job, cls in jobs.items()])
