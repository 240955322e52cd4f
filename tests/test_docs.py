"""The generated docs are current, and the CLI's help is plain text with its own flags per command."""

from __future__ import annotations

from pathlib import Path

import pytest

from mart_dist.cli import JOBS, build_parser, main
from mart_dist.config_reference import document, field_comments, rows
from mart_dist.jobs.pipeline import PipelineConfig

DOC = Path(__file__).resolve().parents[1] / "docs" / "configuration.md"


def test_the_configuration_reference_is_current():
    configs = {"pipeline": PipelineConfig, **{name: job.config for name, job in JOBS.items()}}
    assert DOC.read_text() == document(configs) + "\n", "regenerate it: mart config all > docs/configuration.md"


def test_the_reference_reads_types_defaults_and_comments_from_the_models():
    from mart_dist.config import CollectConfig, PlanConfig

    table = {k: (t, d, m) for k, t, d, m in rows(CollectConfig)}
    assert table["plan.repeats"][1] == "4" and table["memory_dir"][1] == "required"
    assert table["shard_episodes"][2].startswith("rows per Parquet shard")
    assert "one of " in table["plan.strategy"][0] and "'coverage'" in table["plan.strategy"][0]
    assert field_comments(PlanConfig)["references_per_task"] == "K"


def test_every_command_has_its_own_flags_and_plain_help(capsys):
    for argv, present, absent in [(["pipeline", "--help"], "--fresh", "--dry-run"),
                                  (["evaluate", "--help"], "--dry-run", "--fresh"),
                                  (["ui", "--help"], "--port", "--config")]:  # fmt: skip
        with pytest.raises(SystemExit):
            build_parser().parse_args(argv)
        out = capsys.readouterr().out
        assert present in out and absent not in out and "``" not in out


def test_version_and_config_commands(capsys):
    from mart_dist import __version__

    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"mart-dist {__version__}"
    assert main(["config", "collect-preferences"]) == 0
    assert "plan.references_per_task" in capsys.readouterr().out


# --- the pages a user reads are true: commands, config keys, paths --------------------------------

import re  # noqa: E402
import shlex  # noqa: E402
import typing  # noqa: E402

from pydantic import BaseModel  # noqa: E402

ROOT = DOC.parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]  # docs/experiments/: lab notes, history allowed
FENCE = re.compile(r"```[a-z]*\n(.*?)```", re.S)
TOP = ("mart_dist/", "jobs/", "docs/", "bench/", "tests/", ".ci/", "cluster.yaml", "pyproject.toml", "README.md")


def _configs() -> dict:
    return {"pipeline": PipelineConfig, **{name: job.config for name, job in JOBS.items()}}


def _commands(text: str) -> list[str]:
    """Every `mart ...` command of a page: the lines of its code blocks, and its inline code."""
    lines = [ln for block in FENCE.findall(text) for ln in block.replace("\\\n", " ").splitlines()]
    lines += re.findall(r"`((?:\.venv/bin/)?mart [^`]+)`", FENCE.sub("", text))
    out = []
    for ln in lines:
        ln = re.split(r" #| [|>] ", ln)[0].strip()
        m = re.search(r"(?:^|\s|-- )((?:\.venv/bin/)?mart\s+[a-z][a-z-]*(?:\s.*)?)$", ln)
        if m and "<" not in m.group(1) and "..." not in m.group(1):
            out.append(m.group(1).removeprefix(".venv/bin/"))
    return out


def _model_of(annotation):
    for arg in (annotation, *typing.get_args(annotation)):
        if isinstance(arg, type) and issubclass(arg, BaseModel):
            return arg
    return None


# the pipeline's sections take the fields of these jobs' configs
SECTIONS = {"build_memory": "build-memory", "scene_encoder": "pretrain-scene-encoder", "index": "index-memory",
            "pretrain": "pretrain-retriever", "collect": "collect-preferences", "train": "train-retriever",
            "evaluate": "evaluate"}  # fmt: skip


def key_exists(cls, dotted: str) -> bool:
    """Whether ``a.b.c`` names a field of config class ``cls`` (a mapping field ends the walk)."""
    for i, part in enumerate(dotted.split(".")):
        field = cls.model_fields.get(part) if cls is not None else None
        if field is None:
            return False
        if cls is PipelineConfig and part in SECTIONS:
            cls = JOBS[SECTIONS[part]].config
            continue
        cls = _model_of(field.annotation)
        if cls is None:
            return typing.get_origin(field.annotation) is dict or i == len(dotted.split(".")) - 1
    return True


def check_command(command: str) -> str | None:
    """What is wrong with a documented command (None: it parses, and its config and overrides are valid)."""
    from mart_dist.config import ConfigError, load_config

    argv = [a.split("|")[0] for a in shlex.split(command)[1:]]  # `list|verify|remove`: alternatives
    if len(argv) == 1 and argv[0] in build_parser()._subparsers._group_actions[0].choices:
        return None  # a command named, not run
    try:
        args = build_parser().parse_args(argv)
    except SystemExit:
        return f"`{command}` does not parse"
    if args.command not in _configs() or "--help" in argv:
        return None
    cls = _configs()[args.command]
    path = getattr(args, "config", None) or (
        Path(f"jobs/pipeline_{args.preset}.yaml" if getattr(args, "preset", None) else "jobs/pipeline.yaml")
    )
    bad = [o for o in args.overrides if not key_exists(cls, o.partition("=")[0])]
    if bad:
        return f"`{command}`: no such key {bad[0].partition('=')[0]!r} in {args.command}'s config"
    if (ROOT / path).exists() and str(path).startswith("jobs/"):
        try:
            load_config(ROOT / path, cls, args.overrides)
        except ConfigError as e:
            return f"`{command}`: {e}"
    return None


def named_keys(text: str) -> list[str]:
    """Backticked dotted names whose first part is a field of some job's config: config keys."""
    firsts = {f for c in _configs().values() for f in c.model_fields}
    keys = re.findall(r"`([a-z_][a-z0-9_]*(?:\.[a-z_][a-z0-9_]*)+)(?:[:=][^`]*)?`", text)
    return [k for k in keys if k.split(".")[0] in firsts and not _file_or_api(k)]


def _file_or_api(name: str) -> bool:
    """`index.json`, `ray.get`, `mlflow.log_metric`: a file or a library's function, not a key."""
    import importlib

    first, rest = name.split(".", 1)
    if rest.split(".")[-1] in ("json", "yaml", "md", "py", "png", "parquet", "db", "txt", "npy", "faiss"):
        return True
    try:
        return hasattr(importlib.import_module(first), rest.split(".")[0])
    except ImportError:
        return False


def named_paths(page: Path, text: str) -> list[str]:
    """Relative links, and backticked repository paths (under the project's top-level folders)."""
    links = [t.split("#")[0] for t in re.findall(r"\]\(([^)\s]+)\)", text) if not re.match(r"[a-z]+:", t)]
    ticked = [t for t in re.findall(r"`([^`\s]+)`", text) if t.startswith(TOP) and not re.search(r"[<*{$]", t)]
    return [str((page.parent / link).relative_to(ROOT)) if link else "" for link in links if link] + [
        t.split(":")[0] for t in ticked
    ]


def _exists(path: str) -> bool:
    return (ROOT / path).exists() or (ROOT / "mart_dist" / path).exists()


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_command_key_and_path_a_page_names_is_real(page):
    text = page.read_text()
    problems = [p for c in _commands(text) if (p := check_command(c))]
    problems += [f"`{k}`: no such config key" for k in named_keys(text) if not any(key_exists(c, k) for c in _configs().values())]
    problems += [f"{p}: no such file" for p in named_paths(page, text) if not _exists(p)]
    assert not problems, f"{page.name}:\n" + "\n".join(problems)


@pytest.mark.parametrize("config", sorted((ROOT / "jobs").glob("*.yaml")), ids=lambda p: p.name)
def test_every_job_config_header_names_only_files_that_exist(config):
    header = "".join(ln for ln in config.read_text().splitlines(True) if ln.startswith("#"))
    named = [t.rstrip(".,:;)") for t in re.findall(r"[\w./-]+\.(?:py|yaml|md|json|parquet)\b", header)]
    missing = [n for n in named if "/" in n and n.startswith(TOP) and not _exists(n)]
    missing += [
        n for n in named if "/" not in n and n.endswith(".yaml") and not any((d / n).exists() for d in (ROOT, ROOT / "jobs"))
    ]
    assert not missing, f"{config.name} names {missing}"


def test_the_docs_checks_catch_a_broken_command_key_and_path():
    assert check_command("mart pipeline --config jobs/pipeline.yaml collect.plan.repeats=2") is None
    assert "does not parse" in check_command("mart pipline --preset smoke")
    assert "no such key 'collect.plan.repeat'" in check_command("mart pipeline collect.plan.repeat=2")
    assert "invalid config" in check_command("mart pipeline collect.plan.repeats=zero")
    assert named_keys("set `planner.max_dropped_share` and `ray.num_actor`") == ["planner.max_dropped_share", "ray.num_actor"]
    assert not any(key_exists(c, "ray.num_actor") for c in _configs().values())
    assert [p for p in named_paths(ROOT / "README.md", "see `jobs/nope.yaml` and [x](docs/results.md)") if not _exists(p)] == [
        "jobs/nope.yaml"
    ]
