"""``deft`` as a user meets it, in real processes: a rejection is one line, Ctrl-C and SIGTERM
stop a command within 5 s and leave no process behind, and nothing it started survives a
``kill -9``. Flows run against the local Prefect server, which later commands reuse and
which stops itself when idle."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path

import psutil
import pytest

from pipelines.runtime.prefect_server import ensure_prefect_api, read_state
from pipelines.runtime.processes import STOP_SECONDS, stop_processes
from tests.conftest import free_port, snapshot, store_with

DEFT = Path(sys.executable).parent / "deft"


def _start(*args: str, env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [str(DEFT), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=env or dict(os.environ), start_new_session=True,
    )  # fmt: skip


def _descendants(pid: int) -> list[psutil.Process]:
    spared = {state.pid} if (state := read_state()) else set()
    return [p for p in psutil.Process(pid).children(recursive=True) if p.pid not in spared]


def _gone_within(processes: list[psutil.Process], seconds: float) -> list[psutil.Process]:
    """The processes still running after ``seconds`` (zombies count as gone)."""
    deadline = time.monotonic() + seconds
    alive = processes
    while alive and time.monotonic() < deadline:
        time.sleep(0.1)
        alive = [p for p in alive if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
    return alive


def _wait_for(condition: Callable[[], bool], seconds: float, what: str) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.2)


FINISH = """
import atexit, sys, threading, time
from concurrent.futures import ThreadPoolExecutor
from pipelines.runtime.processes import finish
atexit.register(print, "atexit handler ran", flush=True)
threading.Thread(target=lambda: (time.sleep(0.5), print("worker thread done"))).start()
pool = ThreadPoolExecutor(1)  # kept: its idle worker waits for work until the exit hook
pool.submit(time.sleep, 0.1).result()
open("out.txt", "w").write("written")
finish(sys.argv[1] if sys.argv[1] == "message" else int(sys.argv[1]))
"""


@pytest.mark.parametrize(("code", "status"), [("0", 0), ("3", 3), ("message", 1)])
def test_finish_exits_as_the_interpreter_does(tmp_path: Path, code: str, status: int) -> None:
    """``deft`` skips the interpreter's teardown, not what a normal exit does first (and
    exits with an idle thread pool, where joining every thread hung)."""
    done = subprocess.run(
        [sys.executable, "-c", FINISH, code], cwd=tmp_path, capture_output=True, text=True,
        env=os.environ | {"PYTHONPATH": str(Path(__file__).parents[2])}, timeout=60,
    )  # fmt: skip
    assert done.returncode == status, done.stderr
    assert done.stdout.splitlines() == ["worker thread done", "atexit handler ran"]
    assert done.stderr == ("message\n" if code == "message" else "")
    assert (tmp_path / "out.txt").read_text() == "written"


UNREAPED = """
import subprocess, sys, time, signal
signal.signal(signal.SIGTERM, signal.SIG_IGN)  # as a busy worker might: it needs SIGKILL
child = subprocess.Popen([sys.executable, "-c", "pass"])  # never waited for: a zombie
print(child.pid, flush=True)
time.sleep(60)
"""


def test_stopping_kills_what_ignores_sigterm_and_does_not_wait_on_zombies() -> None:
    """A zombie is as good as gone (where the init process never reaps orphans, waiting for
    one lasted the whole grace period), and a process that ignores SIGTERM gets SIGKILL."""
    stubborn = subprocess.Popen([sys.executable, "-c", UNREAPED], stdout=subprocess.PIPE, text=True)
    try:
        assert stubborn.stdout is not None
        zombie = psutil.Process(int(stubborn.stdout.readline()))
        _wait_for(lambda: zombie.status() == psutil.STATUS_ZOMBIE, 10, "the zombie")
        start = time.monotonic()
        stop_processes([zombie], STOP_SECONDS)
        assert time.monotonic() - start < 0.2
        start = time.monotonic()
        stop_processes([psutil.Process(stubborn.pid)], STOP_SECONDS)
        assert stubborn.wait(timeout=5) == -signal.SIGKILL
        assert STOP_SECONDS <= time.monotonic() - start < STOP_SECONDS + 1.0
    finally:
        stubborn.kill()
        stubborn.wait()


def test_a_rejected_input_is_one_line_without_a_traceback(tmp_path: Path) -> None:
    """The CSV reaches the ingest flow (Prefect logs the failed task run to its API only)."""
    bad = tmp_path / "bad.csv"
    bad.write_text("u,y\n1,2\nnan,3\n1,2\n")
    store = store_with(tmp_path / "store", "furnace")
    before = snapshot(store)
    done = _start(
        "ingest", "--csv", str(bad), "--inputs", "u", "--outputs", "y", "--dt", "1",
        "--name", "bad", "--store", str(store),
    )  # fmt: skip
    out, err = done.communicate(timeout=300)
    assert done.returncode == 1, out + err
    assert "Traceback" not in out + err
    lines = [line for line in (out + err).splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(bad) in lines[0]
    assert "NaN" in lines[0]
    assert snapshot(store) == before


def test_debug_shows_the_traceback(tmp_path: Path) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("u,y\n1,2\nnan,3\n1,2\n")
    done = _start(
        "--debug", "ingest", "--csv", str(bad), "--inputs", "u", "--outputs", "y", "--dt", "1",
        "--name", "bad", "--store", str(tmp_path / "store"),
    )  # fmt: skip
    out, err = done.communicate(timeout=300)
    assert done.returncode == 1 and "Traceback (most recent call last)" in out + err


def _busy_worker_thread(pid: int) -> bool:
    """A thread of ``pid`` other than its main one spent over half of 0.5 s on the CPU."""
    process = psutil.Process(pid)
    before = {t.id: t.user_time + t.system_time for t in process.threads()}
    time.sleep(0.5)
    after = {t.id: t.user_time + t.system_time for t in process.threads()}
    return any(t - before.get(i, t) > 0.25 for i, t in after.items() if i != pid)


@pytest.fixture(params=["dask", "sequential"])
def long_benchmark(
    request: pytest.FixtureRequest, tmp_path: Path, own_tracking_store: str
) -> Iterator[subprocess.Popen[str]]:
    """``deft bench sysid`` of MSGP (about a minute per job) on a local Dask cluster or on
    the sequential runner (a worker thread of the command's process), started and running
    its first job."""
    store = store_with(tmp_path / "store", "dryer")
    bench = _start(
        "bench", "sysid", "--datasets", "dryer", "--models", "msgp", "--seeds", "3",
        "--runner", request.param, "--workers", "1", "--json", str(tmp_path / "bench.json"),
        "--store", str(store),
    )  # fmt: skip

    def training() -> bool:  # a Dask worker process, or the job's thread, is up and busy
        try:
            if request.param == "sequential":
                return _busy_worker_thread(bench.pid)
            workers = [p for p in _descendants(bench.pid) if "spawn_main" in " ".join(p.cmdline())]
            return any(w.cpu_percent(0.5) > 50 for w in workers)
        except psutil.NoSuchProcess:  # a helper process ended while it was looked at
            return False

    _wait_for(training, 180, "a busy job")
    try:
        yield bench
    finally:
        if bench.poll() is None:
            os.killpg(bench.pid, signal.SIGKILL)
            bench.wait()


@pytest.mark.parametrize(
    ("signum", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["SIGINT", "SIGTERM"]
)
def test_a_signal_stops_a_benchmark_within_5_s_and_leaves_no_process(
    long_benchmark: subprocess.Popen[str], signum: int, code: int
) -> None:
    import mlflow

    children = _descendants(long_benchmark.pid)
    assert long_benchmark.poll() is None
    long_benchmark.send_signal(signum)  # to the process alone, as `kill` does
    start = time.monotonic()
    _, err = long_benchmark.communicate(timeout=30)
    assert time.monotonic() - start < 5.0
    assert long_benchmark.returncode == code, err  # what it printed, when it fails
    assert f"interrupted ({signal.Signals(signum).name})" in err and "Traceback" not in err
    # what the command did not stop, its watcher does: SIGTERM, SIGKILL after STOP_SECONDS
    assert _gone_within(children, STOP_SECONDS + 1.0) == []
    # the benchmark's run ended as an interrupt, not as a failure or still running
    runs = mlflow.search_runs(search_all_experiments=True, output_format="list")
    assert {run.info.status for run in runs} == {"KILLED"}


def _ui(port: int) -> subprocess.Popen[str]:
    ui = _start("ui", "--port", str(port))

    def answers() -> bool:
        assert ui.poll() is None, ui.communicate()
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=1):
                return True
        except OSError:
            return False

    _wait_for(answers, 120, "the MLflow UI")
    return ui


def _port_closed(port: int) -> bool:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=1):
            return False
    except OSError:
        return True


def test_sigterm_stops_the_mlflow_ui_and_its_server(own_tracking_store: str) -> None:
    port = free_port()
    ui = _ui(port)
    children = _descendants(ui.pid)
    assert children
    ui.send_signal(signal.SIGTERM)
    ui.communicate(timeout=10)
    assert ui.returncode == 143
    assert _gone_within(children, 5.0) == [] and _port_closed(port)


def test_after_kill_9_no_server_it_started_keeps_running(own_tracking_store: str) -> None:
    port = free_port()
    ui = _ui(port)
    children = _descendants(ui.pid)
    ui.kill()
    ui.wait()
    assert _gone_within(children, 5.0) == [] and _port_closed(port)


def test_the_local_prefect_server_is_reused_and_stops_when_idle(tmp_path: Path) -> None:
    """A Prefect home of its own: the first command starts a server, the second reuses it,
    and with no command left it stops after its idle time."""
    env = dict(os.environ) | {"PREFECT_HOME": str(tmp_path / "home")}
    env.pop("PREFECT_API_URL")
    env["DEFT_PREFECT_IDLE_SECONDS"] = "3"
    csv = tmp_path / "rig.csv"
    csv.write_text("u,y\n" + "".join(f"{k % 7},{k % 5}\n" for k in range(50)))
    args = ["ingest", "--csv", str(csv), "--inputs", "u", "--outputs", "y", "--dt", "1"]
    args += ["--store", str(tmp_path / "store"), "--test-fraction", "0.3"]
    servers = []
    for name in ("first", "second"):
        done = _start(*args, "--name", name, env=env)
        out, err = done.communicate(timeout=300)
        assert done.returncode == 0, out + err
        state = (tmp_path / "home" / "deft-server.json").read_text()
        servers.append(state)
    assert servers[0] == servers[1]
    old_home = os.environ["PREFECT_HOME"]
    os.environ["PREFECT_HOME"] = env["PREFECT_HOME"]
    try:
        server = read_state()
    finally:
        os.environ["PREFECT_HOME"] = old_home
    assert server is not None
    process = psutil.Process(server.pid)
    assert _gone_within([process], 60.0) == []
    assert not (tmp_path / "home" / "deft-server.json").exists()
    assert ensure_prefect_api() == os.environ["PREFECT_API_URL"]  # the session's is untouched
