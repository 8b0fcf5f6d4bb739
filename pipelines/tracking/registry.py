"""Dynamics models in the MLflow registry: a pyfunc flavour, registration and the champion.

The logged model is "models from code" (:mod:`pipelines.tracking.pyfunc_model` builds it) with the
model folder of :mod:`sysid.persistence` as its artifact: loading it needs the installed
``deft`` package and reads JSON and safetensors, never a pickle.

Pyfunc input: one row per time step, the input columns ``u.<name>`` for every step and the
output columns ``y.<name>`` holding the first ``L`` measured outputs (later rows are
ignored, NaN allowed); an optional ``experiment`` column predicts several experiments in
one call. Output: ``mean.y.<name>`` and ``std.y.<name>`` per step in the dataset's units
(rows before ``L``: the model's estimate of the given outputs).
"""

from __future__ import annotations

import contextlib
import io
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from mlflow.pyfunc.model import PythonModel, PythonModelContext

from pipelines.runtime.config import verbose
from pipelines.tracking.predictors import ddopg_predictor, dynamics_predictor, policy_predictor
from sysid.persistence import ModelSpec, TrainedModel, load_model

CHAMPION = "champion"
RMSE_TAG = "rmse"
PYFUNC_CODE = Path(__file__).with_name("pyfunc_model.py")


def registered_name(dataset: str, model: str) -> str:
    """``<dataset>-<model>``."""
    return f"{dataset}-{model}"


class DeftModel(PythonModel):
    """Every Deft model behind MLflow's pyfunc interface; the artifact's name says which:
    ``model`` a sysid dynamics model (free simulation, above), ``policy`` a tuned PID and
    ``pilco_dynamics`` a PILCO-PID dynamics model (:mod:`pipelines.tracking.policy_registry`),
    ``ddopg_policy`` a DD-OPG policy (:mod:`pipelines.flows.train_ddopg`)."""

    def __init__(self) -> None:
        self.predictor: Any = None

    def load_context(self, context: PythonModelContext) -> None:
        artifacts = context.artifacts
        if "model" in artifacts:
            trained = load_model(artifacts["model"])
            self.predictor = lambda frame: predict_frame(trained, frame)
        elif "policy" in artifacts:
            self.predictor = policy_predictor(artifacts["policy"])
        elif "pilco_dynamics" in artifacts:
            self.predictor = dynamics_predictor(artifacts["pilco_dynamics"])
        elif "ddopg_policy" in artifacts:
            self.predictor = ddopg_predictor(artifacts["ddopg_policy"])
        else:
            raise ValueError(f"no Deft artifact among {sorted(artifacts)}")

    def predict(
        self,
        context: PythonModelContext | None,
        model_input: pd.DataFrame,
        params: dict[str, Any] | None = None,
    ) -> pd.DataFrame:
        if self.predictor is None:
            raise RuntimeError("DeftModel.predict before load_context")
        frame: pd.DataFrame = self.predictor(model_input)
        return frame


def predict_frame(trained: TrainedModel, frame: pd.DataFrame) -> pd.DataFrame:
    """Free simulation of each experiment in ``frame`` (see the module docstring).

    Raises:
        ValueError: naming missing columns, or NaN where inputs or initial outputs belong.
    """
    spec = trained.spec
    if missing := [c for c in spec.inputs + spec.outputs if c not in frame.columns]:
        raise ValueError(
            f"input frame lacks columns {missing} (needs {spec.inputs + spec.outputs})"
        )
    groups = frame.groupby("experiment", sort=False) if "experiment" in frame else [(None, frame)]
    parts = []
    for name, part in groups:
        u = part[spec.inputs].to_numpy(np.float64)
        y_init = part[spec.outputs].to_numpy(np.float64)[: trained.lag]
        where = f"experiment '{name}'" if name is not None else "input frame"
        if np.isnan(u).any() or np.isnan(y_init).any():
            raise ValueError(f"{where}: NaN in the inputs or in the first {trained.lag} outputs")
        mean, std = trained.predict(u, y_init)
        out = pd.DataFrame(
            {f"mean.{c}": mean[:, k] for k, c in enumerate(spec.outputs)}
            | {f"std.{c}": std[:, k] for k, c in enumerate(spec.outputs)},
            index=part.index,
        )
        if name is not None:
            out.insert(0, "experiment", name)
        parts.append(out)
    return pd.concat(parts)


def signature(spec: ModelSpec) -> Any:
    """Input columns (inputs, outputs, optional experiment) and the mean/std outputs."""
    from mlflow.models import ModelSignature
    from mlflow.types import ColSpec, Schema, TensorSpec

    inputs: list[ColSpec | TensorSpec] = [ColSpec("double", c) for c in spec.inputs + spec.outputs]
    inputs.append(ColSpec("string", "experiment", required=False))
    outputs: list[ColSpec | TensorSpec] = [
        ColSpec("double", f"{kind}.{c}") for kind in ("mean", "std") for c in spec.outputs
    ]
    return ModelSignature(inputs=Schema(inputs), outputs=Schema(outputs))


def log_pyfunc(model_folder: Path, spec: ModelSpec, name: str = "model") -> str:
    """Log the saved model folder as the pyfunc model ``name`` of the active run (the
    registered name, so the UI's logged models tell apart); returns its URI."""
    return log_deft_model("model", model_folder, signature(spec), name)


def log_deft_model(kind: str, folder: Path, model_signature: Any, name: str = "model") -> str:
    """Log a saved folder as the ``kind`` artifact of a :class:`DeftModel`; returns its URI."""
    import mlflow

    with warnings.catch_warnings():
        # the signature documents the input; an example would make MLflow run a prediction
        warnings.filterwarnings("ignore", message=".*An input example was not provided")
        info = mlflow.pyfunc.log_model(
            name=name,
            python_model=str(PYFUNC_CODE),
            artifacts={kind: str(folder)},
            signature=model_signature,
            # the package itself; naming it skips MLflow's slow requirement inference
            pip_requirements=["deft"],
        )
    return str(info.model_uri)


def download_deft_artifacts(model_uri: str) -> dict[str, Path]:
    """Download a registered Deft model: the folder of each of its artifacts, by kind
    (``model``: a sysid model, ``pilco_dynamics``, ``pid_policy``, ...).

    Raises:
        ValueError: when the URI names no model, or a model that is not a Deft model.
    """
    import mlflow
    import yaml
    from mlflow.exceptions import MlflowException

    try:
        local = Path(mlflow.artifacts.download_artifacts(artifact_uri=model_uri))
    except (MlflowException, OSError) as error:
        raise ValueError(f"model URI '{model_uri}': {str(error).splitlines()[0]}") from None
    try:
        flavor = yaml.safe_load((local / "MLmodel").read_text())["flavors"]["python_function"]
        return {str(k): local / str(v["path"]) for k, v in flavor["artifacts"].items()}
    except (OSError, KeyError, TypeError, AttributeError, yaml.YAMLError):
        raise ValueError(f"model URI '{model_uri}' is not a Deft model") from None


def download_deft_artifact(model_uri: str, kind: str, what: str) -> Path:
    """Download a registered Deft model and return the folder of its ``kind`` artifact.

    Raises:
        ValueError: when the URI names no model, or a model that is not ``what``.
    """
    folder = download_deft_artifacts(model_uri).get(kind)
    if folder is None:
        raise ValueError(f"model URI '{model_uri}' is not {what}")
    return folder


def register(
    model_uri: str, name: str, rmse: float | None, run_id: str, score: str = RMSE_TAG,
    lineage: dict[str, str] | None = None, description: str | None = None,
) -> tuple[str, bool]:  # fmt: skip
    """Register a logged model; move ``champion`` to it when its ``score`` (lower is better;
    the test RMSE for dynamics models) beats the champion's.

    Call only after the model's artifacts are logged: a version is then never left pointing
    at missing files, even when the process dies right here.

    ``lineage`` (tags: what the model came from) is recorded on the version;
    ``description`` on the registered model, when it has none yet.

    Returns:
        The new version and whether it became the champion.
    """
    import mlflow
    from mlflow.exceptions import MlflowException

    client = mlflow.MlflowClient()
    tags = {"run_id": run_id} | ({score: repr(rmse)} if rmse is not None else {})
    tags |= lineage or {}
    # MLflow prints two lines per registration to stderr; the caller reports the version
    quiet = contextlib.nullcontext() if verbose() else contextlib.redirect_stderr(io.StringIO())
    with quiet:
        version = mlflow.register_model(model_uri, name, tags=tags)
    if description and not client.get_registered_model(name).description:
        client.update_registered_model(name, description=description)
    if rmse is None:  # a diverged model is registered for inspection, never champion
        return str(version.version), False
    try:
        champion = client.get_model_version_by_alias(name, CHAMPION)
        best = float(champion.tags.get(score, "inf"))
    except MlflowException:  # no champion yet
        best = float("inf")
    if rmse < best:
        client.set_registered_model_alias(name, CHAMPION, version.version)
        return str(version.version), True
    return str(version.version), False


@dataclass(frozen=True)
class ChampionCheck:
    """A champion reloaded through MLflow and re-evaluated on its dataset's test split."""

    name: str
    version: str
    logged_rmse: float
    reproduced_rmse: float

    @property
    def relative_error(self) -> float:
        return abs(self.reproduced_rmse - self.logged_rmse) / abs(self.logged_rmse)


def champions() -> list[tuple[str, str, float]]:
    """``(registered model, champion version, its RMSE)`` for every dynamics model with a
    champion (policies' champions carry other scores and are left out)."""
    import mlflow
    from mlflow.exceptions import MlflowException

    client = mlflow.MlflowClient()
    found = []
    for registered in client.search_registered_models():
        try:
            version = client.get_model_version_by_alias(registered.name, CHAMPION)
        except MlflowException:
            continue
        if RMSE_TAG not in version.tags:
            continue
        found.append((registered.name, str(version.version), float(version.tags[RMSE_TAG])))
    return sorted(found)


def verify_champion(name: str, store: str | Path) -> ChampionCheck:
    """Load ``models:/<name>@champion`` with pyfunc and recompute its test RMSE from the store.

    The RMSE pools the predicted samples ``t >= L`` of all test experiments, as the
    benchmark's does.
    """
    import mlflow

    from sysid.data import read_dataset

    client = mlflow.MlflowClient()
    version = client.get_model_version_by_alias(name, CHAMPION)
    run = client.get_run(version.tags["run_id"])
    dataset = read_dataset(store, run.data.params["dataset"])
    model = mlflow.pyfunc.load_model(f"models:/{name}@{CHAMPION}")
    lag = max(dataset.protocol.history_u, dataset.protocol.history_y)
    outputs = [c.column for c in dataset.outputs]
    errors = []
    for e in dataset.split("test"):
        frame = pd.DataFrame(e.u, columns=[c.column for c in dataset.inputs])
        frame[outputs] = np.where(np.arange(e.num_samples)[:, None] < lag, e.y, np.nan)
        predicted = model.predict(frame)
        mean = predicted[[f"mean.{c}" for c in outputs]].to_numpy()
        errors.append((mean - e.y)[lag:])
    reproduced = float(np.sqrt(np.mean(np.concatenate(errors) ** 2)))
    return ChampionCheck(name, str(version.version), run.data.metrics["rmse"], reproduced)


DynamicsModel = DeftModel
"""The class's name before commit dff307f: the code file of a model registered then imports
it, so registries from that time keep loading (their ARX champions never get replaced)."""
