"""The MLflow "model from code" of every Deft model (see :mod:`pipelines.tracking.registry`).

MLflow copies this file into every logged model and runs it on load.
"""

from mlflow.models import set_model

from pipelines.tracking.registry import DeftModel

set_model(DeftModel())
