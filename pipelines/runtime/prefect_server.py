"""The local Prefect API that flows run against on one machine: started once, then reused.

Prefect's own embedded mode starts a temporary API server in every process that runs a
flow: 20-30 s of start-up on two cores (importing ``prefect.server`` alone takes 5-10 s),
and a server left listening when the process is killed. Deft instead starts one local
server the first time a command needs it, as its own session (Ctrl-C in a terminal does
not reach it), and every later command reuses it. The server runs the services of
Prefect's embedded mode (no UI, no scheduler) on Prefect's database in ``PREFECT_HOME``,
binds 127.0.0.1, and stops itself once no Deft process has used it for
``DEFT_PREFECT_IDLE_SECONDS`` (default 600): every process that uses it holds a shared
``flock`` on a file, which the kernel releases when the process ends, however it ends.

Setting ``PREFECT_API_URL`` (a shared Prefect server) bypasses all of this.

Files in ``PREFECT_HOME``: ``deft-server.json`` (pid, port, start time, versions),
``deft-server.log`` (the server's output), ``deft-server.lock`` (held while starting),
``deft-clients.lock`` (shared by the users).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import IO, Any

from pipelines.runtime.files import write_text

IDLE_SECONDS = 600.0
POLL_SECONDS = 0.2
START_LIMIT_SECONDS = 900.0  # 20-30 s idle here; minutes on a machine that is very busy

# what Prefect's own temporary server sets: embedded-mode services, no UI
SERVER_ENV = {"PREFECT_UI_ENABLED": "0", "PREFECT__SERVER_EPHEMERAL": "1"}

_client_lock: IO[str] | None = None  # held for the life of this process once used


class PrefectServerError(RuntimeError):
    """The local Prefect server could not be started; the message says why and where."""


@dataclass(frozen=True)
class ServerState:
    pid: int
    port: int
    started: float
    """The server process' start time (psutil ``create_time``), against pid reuse."""
    python: str
    prefect: str

    @property
    def api_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/api"


def prefect_home() -> Path:
    """Prefect's home folder, where its database and these files live."""
    return Path(os.environ.get("PREFECT_HOME") or "~/.prefect").expanduser()


def _path(name: str) -> Path:
    return prefect_home() / f"deft-{name}"


def _prefect_version() -> str:
    from importlib.metadata import version

    return version("prefect")


def read_state() -> ServerState | None:
    """The recorded server, or ``None`` when there is none or its file is unreadable."""
    try:
        return ServerState(**json.loads(_path("server.json").read_text()))
    except (OSError, ValueError, TypeError):
        return None


def _write_state(state: ServerState) -> None:
    write_text(_path("server.json"), json.dumps(asdict(state)))


def _alive(state: ServerState) -> bool:
    import psutil

    try:
        return bool(abs(psutil.Process(state.pid).create_time() - state.started) < 1.0)
    except psutil.Error:
        return False


def healthy(api_url: str, timeout: float = 2.0) -> bool:
    try:
        with urllib.request.urlopen(f"{api_url}/health", timeout=timeout) as response:
            return bool(response.status == 200)
    except OSError:
        return False


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _hold_client_lock() -> None:
    """A shared lock for the life of this process: the server does not idle out under us."""
    global _client_lock
    if _client_lock is None:
        handle = open(_path("clients.lock"), "a")  # noqa: SIM115 - held until exit
        fcntl.flock(handle, fcntl.LOCK_SH)
        _client_lock = handle


def _spawn() -> ServerState:
    import psutil

    port = _free_port()
    log = open(_path("server.log"), "ab")  # noqa: SIM115 - handed to the child
    try:
        process = subprocess.Popen(
            [sys.executable, "-m", "pipelines.runtime.prefect_server", str(port)],
            env=os.environ | SERVER_ENV, stdin=subprocess.DEVNULL, stdout=log,
            stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip
    finally:
        log.close()
    state = ServerState(
        process.pid, port, psutil.Process(process.pid).create_time(), sys.executable,
        _prefect_version(),
    )  # fmt: skip
    _write_state(state)
    return state


def _wait_healthy(state: ServerState, progress: Callable[[str], None] | None) -> bool:
    """Wait while the server process lives: a busy machine slows the start, it does not fail
    it (only a server silent for :data:`START_LIMIT_SECONDS` does)."""
    said = False
    deadline = time.monotonic() + START_LIMIT_SECONDS
    while _alive(state) and time.monotonic() < deadline:
        if healthy(state.api_url):
            return True
        if progress is not None and not said:
            progress(f"starting the local Prefect server on 127.0.0.1:{state.port}")
            said = True
        time.sleep(POLL_SECONDS)
    return False


def ensure_prefect_api(progress: Callable[[str], None] | None = None) -> str:
    """Point Prefect at a running API and return its URL; start the local server if needed.

    Args:
        progress: called once with a line to show when a start has to be waited for.

    Raises:
        PrefectServerError: when a started server exits, or stays silent, before it answers.
    """
    if url := os.environ.get("PREFECT_API_URL"):
        return url
    prefect_home().mkdir(parents=True, exist_ok=True)
    _hold_client_lock()
    versions = (sys.executable, _prefect_version())
    with open(_path("server.lock"), "a") as starting:
        fcntl.flock(starting, fcntl.LOCK_EX)  # one starter; the others wait here
        state = read_state()
        reusable = state is not None and (state.python, state.prefect) == versions
        if state is None or not reusable or not _alive(state):
            state = _spawn()
    if not _wait_healthy(state, progress):
        log = _path("server.log")
        tail = log.read_text(errors="replace").strip().splitlines()[-3:] if log.exists() else []
        raise PrefectServerError(
            f"the local Prefect server (pid {state.pid}, port {state.port}) exited or stayed "
            f"silent before it answered; its log {log} ends: {' | '.join(tail) or '(empty)'}"
        )
    os.environ["PREFECT_API_URL"] = state.api_url
    return state.api_url


def stop_server(timeout: float = 10.0) -> ServerState | None:
    """Stop the recorded local server (SIGTERM, then SIGKILL); the state it had, or ``None``."""
    import psutil

    state = read_state()
    if state is not None and _alive(state):
        with contextlib.suppress(psutil.NoSuchProcess):
            server = psutil.Process(state.pid)
            server.terminate()
            try:
                server.wait(timeout)
            except psutil.TimeoutExpired:
                server.kill()
    else:
        state = None
    _path("server.json").unlink(missing_ok=True)
    return state


def _idle_watch(server: Any, idle_seconds: float) -> None:
    """Stop the server once no client has held the shared lock for ``idle_seconds``."""
    last_used = time.monotonic()
    with open(_path("clients.lock"), "a") as handle:
        while not server.should_exit:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                last_used = time.monotonic()
            else:
                fcntl.flock(handle, fcntl.LOCK_UN)
                if time.monotonic() - last_used >= idle_seconds:
                    server.should_exit = True
                    return
            time.sleep(min(5.0, idle_seconds / 4))


def serve(port: int) -> None:
    """Run the server in this process (the child that :func:`ensure_prefect_api` starts)."""
    import uvicorn

    idle = float(os.environ.get("DEFT_PREFECT_IDLE_SECONDS") or IDLE_SECONDS)
    config = uvicorn.Config(
        "prefect.server.api.server:create_app", factory=True, host="127.0.0.1", port=port,
        log_level="error", lifespan="on",
    )  # fmt: skip
    server = uvicorn.Server(config)
    threading.Thread(target=_idle_watch, args=(server, idle), daemon=True).start()
    signal.signal(signal.SIGHUP, signal.SIG_IGN)  # a closed terminal does not stop it
    try:
        server.run()
    finally:
        state = read_state()
        if state is not None and state.pid == os.getpid():
            _path("server.json").unlink(missing_ok=True)


if __name__ == "__main__":
    serve(int(sys.argv[1]))
