"""Server mode end to end: a real PostgreSQL, ``mlflow/server.sh`` and ``deft bench sysid``.

Runs with ``make test-integration``; skipped where PostgreSQL's server binaries are not
installed (``apt-get install postgresql``), failed there instead with
``DEFT_REQUIRE_POSTGRES=1`` (CI: ``.ci/run`` installs them).

The dev cluster trusts local connections, so a URI may carry any password: the tests give
one (:data:`PASSWORD`) and check it never shows, in messages or in a process's argv.
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest

from pipelines.tracking.store import EXPERIMENT
from tests.conftest import REPO
from tests.pipelines.test_tracking import command_lines, start_ui, wait_for_health

SERVER_SH = REPO / "mlflow" / "server.sh"
POSTGRES_DEV = REPO / "mlflow" / "postgres-dev.sh"
DEFT = Path(sys.executable).parent / "deft"
MISSING = (
    "PostgreSQL server binaries (initdb, pg_ctl) not found: install them with "
    "`apt-get install postgresql` (or set PG_BIN to their folder)"
)
PASSWORD = "s3cret-pw"


@dataclass(frozen=True)
class Cluster:
    folder: Path
    port: int
    uri: str

    @property
    def secret_uri(self) -> str:
        """:attr:`uri` with :data:`PASSWORD` (the cluster accepts any)."""
        return self.uri.replace("postgres@", f"postgres:{PASSWORD}@")


def postgres_bin() -> Path | None:
    """The folder with initdb and pg_ctl, searched like ``mlflow/postgres-dev.sh`` does."""
    candidates = [os.environ.get("PG_BIN", "")]
    if pg_config := shutil.which("pg_config"):
        done = subprocess.run(
            [pg_config, "--bindir"], capture_output=True, text=True, timeout=10, check=False
        )
        candidates.append(done.stdout.strip())
    versions = Path("/usr/lib/postgresql").glob("*/bin")
    candidates += [str(p) for p in sorted(versions, key=lambda p: int(p.parent.name), reverse=True)]
    for candidate in filter(None, candidates):
        if all((Path(candidate) / tool).is_file() for tool in ("initdb", "pg_ctl")):
            return Path(candidate)
    return None


@pytest.fixture(scope="module")
def pg_bin() -> Path:
    found = postgres_bin()
    if found is None:
        if os.environ.get("DEFT_REQUIRE_POSTGRES") == "1":
            pytest.fail(MISSING)
        pytest.skip(MISSING)
    return found


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def env_without(*prefixes: str, **values: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(prefixes)}
    return env | values


@contextmanager
def running_cluster(pg_bin: Path) -> Iterator[Cluster]:
    """A throwaway cluster from ``postgres-dev.sh``, stopped and deleted afterwards."""
    # Not tmp_path: pytest's base folder is private to root, and PostgreSQL runs as `postgres`.
    folder = Path(tempfile.mkdtemp(prefix="deft-pg-"))
    port = free_port()
    env = env_without("PG", PG_BIN=str(pg_bin))
    try:
        done = subprocess.run(
            [str(POSTGRES_DEV), "start", str(folder), str(port)],
            capture_output=True, text=True, env=env, timeout=120, check=False,
        )  # fmt: skip
        assert done.returncode == 0, done.stdout + done.stderr
        yield Cluster(folder, port, done.stdout.strip().splitlines()[-1])
    finally:
        if (folder / "data" / "PG_VERSION").exists():
            subprocess.run(
                [str(POSTGRES_DEV), "stop", str(folder)],
                capture_output=True, env=env, timeout=90, check=False,
            )  # fmt: skip
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture(scope="module")
def cluster(pg_bin: Path) -> Iterator[Cluster]:
    with running_cluster(pg_bin) as running:
        yield running


@dataclass(frozen=True)
class Server:
    uri: str
    artifacts: Path


@pytest.fixture(scope="module")
def server(cluster: Cluster, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """``mlflow/server.sh`` on a free port, its artifact root in tmp; killed as a group."""
    folder = tmp_path_factory.mktemp("mlflow-server")
    artifacts, port = folder / "artifacts", free_port()
    env = env_without(
        "MLFLOW_",
        DEFT_MLFLOW_BACKEND=cluster.secret_uri,
        DEFT_MLFLOW_ARTIFACTS_DESTINATION=str(artifacts),
        DEFT_MLFLOW_HOST="127.0.0.1",
        DEFT_MLFLOW_PORT=str(port),
    )
    log = folder / "server.log"
    with log.open("wb") as out:
        process = subprocess.Popen(
            [str(SERVER_SH)], stdout=out, stderr=subprocess.STDOUT, env=env,
            start_new_session=True,  # its own group: uvicorn is a child of `mlflow server`
        )  # fmt: skip
    uri = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            assert process.poll() is None, f"server.sh exited:\n{log.read_text()}"
            try:
                with urllib.request.urlopen(f"{uri}/health", timeout=5) as answer:
                    if answer.status == 200:
                        break
            except (urllib.error.URLError, OSError):
                pass
            assert time.monotonic() < deadline, f"no /health in 120 s:\n{log.read_text()}"
            time.sleep(0.5)
        lines = command_lines(process.pid)
        assert len(lines) >= 2, lines  # mlflow server, its uvicorn
        assert not [line for line in lines if PASSWORD in line], "a password in argv"
        yield Server(uri, artifacts)
    finally:
        stop_group(process)
        assert PASSWORD not in log.read_text(), "the server's log shows the password"


def stop_group(process: subprocess.Popen[bytes]) -> None:
    try:
        os.killpg(process.pid, signal.SIGTERM)
        process.wait(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait(timeout=30)
    except ProcessLookupError:
        pass


def deft_bench(folder: Path, tracking_uri: str, timeout: float) -> subprocess.CompletedProcess[str]:
    """``deft bench sysid`` on furnace/arx in a fresh process tracking to ``tracking_uri``."""
    env = env_without(
        "PREFECT_API",  # its own temporary Prefect server, as a user's shell would have
        MLFLOW_TRACKING_URI=tracking_uri,
        # Ignored for a server (it picks the artifact root); a decoy that must stay unused.
        DEFT_MLFLOW_ARTIFACTS=str(folder / "client-artifacts"),
    )
    command = [str(DEFT), "bench", "sysid", "--datasets", "furnace", "--models", "arx"]
    command += ["--seeds", "1", "--json", str(folder / "bench.json")]
    command += ["--store", str(folder / "store")]
    return subprocess.run(
        command, capture_output=True, text=True, env=env, timeout=timeout, check=False, cwd=folder
    )


@pytest.mark.integration
def test_bench_tracks_to_a_server_on_postgresql(
    server: Server, cluster: Cluster, tmp_path: Path
) -> None:
    import psycopg2
    from mlflow import MlflowClient

    done = deft_bench(tmp_path, server.uri, timeout=240)
    output = done.stdout + done.stderr
    assert done.returncode == 0, output
    assert "Traceback" not in output
    assert not (tmp_path / "client-artifacts").exists()

    client = MlflowClient(tracking_uri=server.uri)
    experiment = client.get_experiment_by_name(EXPERIMENT)
    assert experiment is not None
    assert experiment.artifact_location.startswith("mlflow-artifacts:")
    runs = client.search_runs([experiment.experiment_id])
    children = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    assert len(parents) == 1 and len(children) == 1, [r.info.run_name for r in runs]
    child = children[0]
    assert child.data.tags["mlflow.parentRunId"] == parents[0].info.run_id
    assert child.data.params["dataset"] == "furnace" and child.data.params["seed"] == "1"
    assert math.isfinite(child.data.metrics["rmse"])
    assert "git_commit" in parents[0].data.params

    champion = client.get_model_version_by_alias("furnace-arx", "champion")
    assert champion.tags["run_id"] == child.info.run_id

    # Uploaded through the server into its artifact root, not written by the client.
    listed = {a.path for a in client.list_artifacts(child.info.run_id)}
    assert {"predictions.parquet", "prediction.html", "learning_curve.parquet"} <= listed
    stored = {p.relative_to(server.artifacts) for p in server.artifacts.rglob("*") if p.is_file()}
    assert any(child.info.run_id in p.parts and p.name == "predictions.parquet" for p in stored)
    assert any(p.name == "weights.safetensors" for p in stored), "no model weights"

    # The tracking data lives in PostgreSQL itself.
    connection = psycopg2.connect(
        host="127.0.0.1", port=cluster.port, user="postgres", dbname="mlflow", connect_timeout=5
    )
    try:
        with connection.cursor() as cursor:
            cursor.execute("select count(*) from runs")
            assert cursor.fetchone() == (2,)
            cursor.execute("select alias from registered_model_aliases where name = 'furnace-arx'")
            assert cursor.fetchall() == [("champion",)]
    finally:
        connection.close()


@pytest.mark.integration
def test_a_stopped_database_is_refused_quickly(pg_bin: Path, tmp_path: Path) -> None:
    with running_cluster(pg_bin) as stopped:
        subprocess.run(
            [str(POSTGRES_DEV), "stop", str(stopped.folder)],
            capture_output=True, env=env_without("PG", PG_BIN=str(pg_bin)), timeout=90,
            check=True,
        )  # fmt: skip
        start = time.monotonic()
        done = deft_bench(tmp_path, stopped.uri, timeout=60)
        seconds = time.monotonic() - start
        output = done.stdout + done.stderr
        assert done.returncode == 1, output
        assert seconds < 30, f"{seconds:.0f} s to refuse"
        assert "does not answer" in output and f"127.0.0.1:{stopped.port}" in output
        assert "Traceback" not in output
        assert not (tmp_path / "store").exists(), "checked the store only after ingesting"

        # server.sh refuses too, naming the URI without its password.
        secret = stopped.uri.replace("postgres@", "postgres:s3cret@")
        refused = subprocess.run(
            [str(SERVER_SH)], capture_output=True, text=True, timeout=60, check=False,
            env=env_without(
                "MLFLOW_", DEFT_MLFLOW_BACKEND=secret,
                DEFT_MLFLOW_ARTIFACTS_DESTINATION=str(tmp_path / "artifacts"),
                DEFT_MLFLOW_PORT=str(free_port()),
            ),
        )  # fmt: skip
        assert refused.returncode == 1, refused.stdout + refused.stderr
        assert "does not answer" in refused.stderr and "postgres:***@" in refused.stderr
        assert "s3cret" not in refused.stdout + refused.stderr


@pytest.mark.integration
def test_ui_on_postgresql_keeps_the_password_out_of_sight(cluster: Cluster, tmp_path: Path) -> None:
    """`deft ui` on a database URI with a password: it serves, the message hides the
    password, and no process of its tree has it in argv (`ps` shows argv to every user)."""
    port, log = free_port(), tmp_path / "ui.log"
    env = env_without("MLFLOW_", MLFLOW_TRACKING_URI=cluster.secret_uri)
    ui = start_ui(port, env, log)
    try:
        wait_for_health(ui, port, log)
        lines = command_lines(ui.pid)
        assert len(lines) >= 3, lines  # deft ui, mlflow server, uvicorn
        assert not [line for line in lines if PASSWORD in line], "a password in argv"
    finally:
        stop_group(ui)
    shown = log.read_text().replace("\n", "")  # the console wraps long lines
    assert f"MLflow UI on http://127.0.0.1:{port}" in shown and "postgres:***@127.0.0.1" in shown
    assert PASSWORD not in shown
