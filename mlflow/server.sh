#!/usr/bin/env bash
# MLflow tracking server (server mode, mlflow/README.md): a database backend store and one
# shared artifact root that clients upload to through the server.
set -euo pipefail

usage() {
    cat <<'EOF'
usage: DEFT_MLFLOW_BACKEND=URI DEFT_MLFLOW_ARTIFACTS_DESTINATION=DEST mlflow/server.sh [OPTIONS]

Starts `mlflow server` in the foreground (Ctrl-C or SIGTERM stops it) after checking that
the backend database answers; exits 1 with a message naming the URI when it does not.

  DEFT_MLFLOW_BACKEND                backend store, e.g. postgresql+psycopg2://user:pw@host/db
                                     (required; runs, params, metrics and the model registry)
  DEFT_MLFLOW_ARTIFACTS_DESTINATION  shared artifact root: a folder or s3://..., gs://...
                                     (required; clients upload through the server)
  DEFT_MLFLOW_HOST                   interface to bind (default 127.0.0.1)
  DEFT_MLFLOW_PORT                   port (default 5000)
  DEFT_MLFLOW_WORKERS                uvicorn worker processes (default 1)

OPTIONS are passed on to `mlflow server` (see `mlflow server --help`; use --host, not -h).
Clients then set MLFLOW_TRACKING_URI=http://HOST:PORT. MLflow comes from the project's
.venv beside this folder, else from `mlflow` on PATH. Its job-execution runner (GenAI
scorers) stays off unless MLFLOW_SERVER_ENABLE_JOB_EXECUTION=true.
EOF
}

die() {
    echo "server.sh: $*" >&2
    exit 1
}

case "${1:-}" in
    -h | --help) usage; exit 0 ;;
esac

ROOT=$(cd -- "$(dirname -- "${BASH_SOURCE[0]}")/.." && pwd)
if [[ -x "$ROOT/.venv/bin/mlflow" ]]; then
    MLFLOW="$ROOT/.venv/bin/mlflow"
elif command -v mlflow >/dev/null 2>&1; then
    MLFLOW=$(command -v mlflow)
else
    die "no MLflow: neither $ROOT/.venv/bin/mlflow (run \`make install\`) nor \`mlflow\` on PATH"
fi
# The interpreter MLflow runs in has SQLAlchemy (an MLflow dependency) for the check below.
PYTHON="$(dirname -- "$MLFLOW")/python"
[[ -x "$PYTHON" ]] || PYTHON=python3

[[ -n "${DEFT_MLFLOW_BACKEND:-}" ]] ||
    die "set DEFT_MLFLOW_BACKEND to the backend store URI, e.g." \
        "postgresql+psycopg2://postgres@127.0.0.1:55432/mlflow (see -h)"
[[ -n "${DEFT_MLFLOW_ARTIFACTS_DESTINATION:-}" ]] ||
    die "set DEFT_MLFLOW_ARTIFACTS_DESTINATION to the shared artifact root (see -h)"

# The URI travels in the environment, never in argv, so a password never shows in `ps`:
# here to the check, below to `mlflow server` (MLFLOW_BACKEND_STORE_URI is its
# --backend-store-uri), which hands it to its uvicorn workers in their environment too.
DEFT_CHECK_URI="$DEFT_MLFLOW_BACKEND" "$PYTHON" - <<'EOF' || exit 1
import os
import sys
from urllib.parse import urlparse

import sqlalchemy

uri = os.environ["DEFT_CHECK_URI"]
parsed = urlparse(uri)
shown = uri.replace(f":{parsed.password}@", ":***@") if parsed.password else uri
scheme = parsed.scheme.split("+")[0]
if scheme not in ("postgresql", "mysql", "mssql", "sqlite"):
    sys.exit(f"server.sh: backend store {shown}: not a database URI (postgresql://..., sqlite://...)")
# A short timeout: without it a firewalled host hangs for minutes before MLflow gives up.
args = {"connect_timeout": 5} if scheme in ("postgresql", "mysql") else {}
try:
    engine = sqlalchemy.create_engine(uri, connect_args=args)
except ModuleNotFoundError as error:
    # SQLAlchemy 2.1 maps plain postgresql:// to psycopg 3; this project ships psycopg2.
    hint = " (use postgresql+psycopg2://...)" if scheme == "postgresql" else ""
    sys.exit(f"server.sh: backend store {shown}: no database driver '{error.name}'{hint}")
try:
    with engine.connect():
        pass
except Exception as error:  # any driver's error: say why, not a traceback
    orig = getattr(error, "orig", None) or error
    reason = (str(orig).strip().splitlines() or [type(orig).__name__])[0]
    sys.exit(f"server.sh: backend store {shown}: the database does not answer: {reason}")
finally:
    engine.dispose()
EOF

ARTIFACTS=$DEFT_MLFLOW_ARTIFACTS_DESTINATION
if [[ "$ARTIFACTS" != *://* ]]; then
    # A local folder: absolute, so the root does not depend on where the server starts.
    ARTIFACTS=$(realpath -m -- "$ARTIFACTS")
    mkdir -p -- "$ARTIFACTS"
fi

# Job execution spawns a Huey consumer per server; nothing here uses it and 2 cores are few.
export MLFLOW_SERVER_ENABLE_JOB_EXECUTION="${MLFLOW_SERVER_ENABLE_JOB_EXECUTION:-false}"

export MLFLOW_BACKEND_STORE_URI=$DEFT_MLFLOW_BACKEND
exec "$MLFLOW" server \
    --serve-artifacts \
    --artifacts-destination "$ARTIFACTS" \
    --host "${DEFT_MLFLOW_HOST:-127.0.0.1}" \
    --port "${DEFT_MLFLOW_PORT:-5000}" \
    --workers "${DEFT_MLFLOW_WORKERS:-1}" \
    "$@"
