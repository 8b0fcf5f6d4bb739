#!/usr/bin/env bash
# A throwaway local PostgreSQL cluster to try MLflow's server mode with (mlflow/README.md).
set -euo pipefail

usage() {
    cat <<'EOF'
usage: mlflow/postgres-dev.sh start DIR [PORT]   initialise (first time) and start a cluster
       mlflow/postgres-dev.sh stop DIR           stop it (DIR is kept; delete it to discard)
       mlflow/postgres-dev.sh status DIR         exit 0 when it runs

A development cluster in DIR (data in DIR/data, log in DIR/postgres.log, unix socket in
DIR): it listens on 127.0.0.1:PORT only (default 55432), trusts local connections and
skips fsync, so never keep data in it you cannot lose. `start` creates the database
`mlflow` and prints its URI last, e.g.

    postgresql+psycopg2://postgres@127.0.0.1:55432/mlflow

(the driver is explicit: SQLAlchemy 2.1 maps plain postgresql:// to psycopg 3, and this
project installs psycopg2-binary).

Run as root, it runs PostgreSQL as the `postgres` user (PostgreSQL refuses root); DIR must
then be reachable by that user (a fresh folder under /tmp is). Binaries come from
PG_BIN, `pg_config --bindir` or /usr/lib/postgresql/*/bin; install them with
`apt-get install postgresql`.
EOF
}

die() {
    echo "postgres-dev.sh: $*" >&2
    exit 1
}

find_bin() {
    local candidate
    for candidate in "${PG_BIN:-}" "$(pg_config --bindir 2>/dev/null || true)" \
        $(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V -r); do
        if [[ -n "$candidate" && -x "$candidate/initdb" && -x "$candidate/pg_ctl" ]]; then
            echo "$candidate"
            return
        fi
    done
    die "PostgreSQL server binaries (initdb, pg_ctl) not found; install them with" \
        "\`apt-get install postgresql\` (Debian/Ubuntu) or set PG_BIN to their folder"
}

# Run a PostgreSQL command as the cluster's owner: `postgres` when we are root.
as_owner() {
    if [[ $EUID -eq 0 ]]; then
        (cd "$DIR" && runuser -u postgres -- "$@")
    else
        (cd "$DIR" && "$@")
    fi
}

[[ $# -ge 1 ]] || { usage >&2; exit 2; }
case "$1" in
    -h | --help) usage; exit 0 ;;
    start | stop | status) ;;
    *) usage >&2; exit 2 ;;
esac
command=$1
[[ $# -ge 2 ]] || die "$command needs DIR (see -h)"
DIR=$(realpath -m -- "$2")
PORT=${3:-55432}
[[ "$PORT" =~ ^[0-9]+$ ]] || die "PORT must be a number, not '$PORT'"
[[ "$DIR" != *"'"* ]] || die "DIR must not contain a quote: $DIR"
BIN=$(find_bin)
DATA="$DIR/data"

case "$command" in
start)
    mkdir -p "$DIR"
    if [[ $EUID -eq 0 ]]; then
        id postgres >/dev/null 2>&1 || die "no \`postgres\` user to run PostgreSQL as" \
            "(PostgreSQL refuses to run as root); \`apt-get install postgresql\` creates it"
        chown postgres: "$DIR"
        runuser -u postgres -- test -w "$DIR" -a -x "$DIR" ||
            die "the postgres user cannot write $DIR (a parent folder is private);" \
                "choose a fresh folder under /tmp"
    fi
    if [[ ! -f "$DATA/PG_VERSION" ]]; then
        as_owner "$BIN/initdb" --pgdata="$DATA" --username=postgres --auth=trust \
            --encoding=UTF8 --no-instructions >"$DIR/initdb.log" 2>&1 ||
            die "initdb failed; see $DIR/initdb.log"
        # Loopback and our own socket folder only; small and unsynced: it is throwaway.
        cat >>"$DATA/postgresql.conf" <<EOF
listen_addresses = '127.0.0.1'
unix_socket_directories = '$DIR'
max_connections = 50
shared_buffers = 32MB
fsync = off
synchronous_commit = off
full_page_writes = off
EOF
    fi
    if as_owner "$BIN/pg_ctl" --pgdata="$DATA" status >/dev/null 2>&1; then
        PORT=$(sed -n 4p "$DATA/postmaster.pid") # already running: keep its port
    else
        as_owner "$BIN/pg_ctl" --pgdata="$DATA" --log="$DIR/postgres.log" --wait \
            --timeout=60 --options="-p $PORT" start >/dev/null ||
            die "PostgreSQL did not start on 127.0.0.1:$PORT; see $DIR/postgres.log"
    fi
    exists=$(as_owner "$BIN/psql" --host="$DIR" --port="$PORT" --username=postgres \
        --dbname=postgres --tuples-only --no-align \
        --command="select 1 from pg_database where datname = 'mlflow'")
    if [[ "$exists" != 1 ]]; then
        as_owner "$BIN/createdb" --host="$DIR" --port="$PORT" --username=postgres mlflow
    fi
    echo "postgresql+psycopg2://postgres@127.0.0.1:$PORT/mlflow"
    ;;
stop)
    [[ -f "$DATA/PG_VERSION" ]] || die "no cluster in $DIR"
    if as_owner "$BIN/pg_ctl" --pgdata="$DATA" status >/dev/null 2>&1; then
        as_owner "$BIN/pg_ctl" --pgdata="$DATA" --mode=fast --wait --timeout=60 stop >/dev/null
    fi
    ;;
status)
    [[ -f "$DATA/PG_VERSION" ]] || die "no cluster in $DIR"
    as_owner "$BIN/pg_ctl" --pgdata="$DATA" status
    ;;
esac
