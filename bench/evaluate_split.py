"""A finished pipeline's scorer and stage 1 evaluated on another pipeline config's test split.

For a larger evaluation split with the same train side (``jobs/pipeline_480.yaml``): the split's
memory and test index are built in ``OUT`` (skipped when there), and ``evaluate`` runs there with
the finished run's scorer, scene encoder and collection (MART+Abstain's calibration). The results
land in ``OUT/evaluation_<name>/``. ::

    python bench/evaluate_split.py jobs/pipeline_480.yaml runs/pipeline runs/pipeline_480_eval \\
        --methods "PA,RAP,Scene encoder,Scene encoder + RAP,MART,Oracle" --name fusion

Cheaper than ``mart pipeline --config jobs/pipeline_480.yaml``, which also recollects and
retrains on the (identical) train side.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def main() -> None:
    from mart_dist.config import load_config
    from mart_dist.jobs.build_memory import build_memory
    from mart_dist.jobs.evaluate import evaluate
    from mart_dist.jobs.index_memory import index_memory
    from mart_dist.jobs.pipeline import PipelineConfig, stage_configs

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("config", type=Path, help="the pipeline config whose test split to evaluate on")
    p.add_argument("run", type=Path, help="a finished pipeline's output_dir (its scorer, encoder, collection)")
    p.add_argument("out", type=Path)
    p.add_argument("--methods", default="PA,RAP,Scene encoder,Scene encoder + RAP,MART,Oracle")
    p.add_argument("--name", default="split")
    a = p.parse_args()
    from inputs import a_pipeline, require

    require((a.config, "a pipeline config, e.g. jobs/pipeline_480.yaml"))
    a_pipeline(a.run, "scene_encoder/scene_encoder.json", "retriever/scorer", "collect/sr.parquet")
    stages = stage_configs(load_config(a.config, PipelineConfig, [f"output_dir={a.out}"]))
    t = time.monotonic()
    if not (a.out / "memory" / "test.parquet").exists():
        build_memory(stages["memory"])
    index_memory(stages["index"].model_copy(update={"scene_encoder": a.run / "scene_encoder", "splits": ["test"]}))
    print(f"memory and index: {time.monotonic() - t:.0f} s")
    ev = stages["evaluate"].model_copy(
        update={
            "scorer_dir": a.run / "retriever" / "scorer",
            "scene_encoder": a.run / "scene_encoder",
            "abstain_calibration_dir": a.run / "collect",
            "methods": a.methods.split(","),
            "output_dir": a.out / f"evaluation_{a.name}",
        }
    )
    t = time.monotonic()
    evaluate(ev)
    print(f"evaluate: {time.monotonic() - t:.0f} s")


if __name__ == "__main__":
    main()
