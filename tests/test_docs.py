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
