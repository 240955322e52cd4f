"""One pipeline's registration, alone: a run in STORE, a small pyfunc model logged by it, and a
new version of ``mart-scorer`` from it (tests/test_shared_caches.py runs two at once on one store).

    python tests/register_worker.py STORE_URI ROOT

prints the run id and the version.
"""

import sys
from pathlib import Path

import mlflow.pyfunc

from mart_dist.config import MlflowConfig
from mart_dist.retrieval.registry import register
from mart_dist.tracking import create_run, tracking_store


class Constant(mlflow.pyfunc.PythonModel):
    def predict(self, context, model_input, params=None):
        return [0.0] * len(model_input)


def main(uri: str, root: str) -> None:
    run = create_run(MlflowConfig(tracking_uri=uri), Path(root), {"drill": 1}, "register-drill")
    with tracking_store(run.uri), mlflow.start_run(run_id=run.run_id):
        info = mlflow.pyfunc.log_model(name="scorer", python_model=Constant(), pip_requirements=[])
    print(run.run_id, register(run.uri, info.model_uri, "mart-scorer", {"pipeline_run_id": run.run_id}), flush=True)


if __name__ == "__main__":
    main(*sys.argv[1:])
