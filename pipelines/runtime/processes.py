"""How a ``deft`` process ends: Ctrl-C and SIGTERM stop it within seconds, and no process it
started outlives it, not even after a ``kill -9``.

- The first SIGINT or SIGTERM raises :class:`KeyboardInterrupt` in the main thread (during a
  flow run, SIGTERM raises Prefect's ``TerminationSignal``), so ``with`` blocks unwind
  (MLflow runs end as ``KILLED``, temporary files go). Whatever is still running
  :data:`GRACE_SECONDS` later (a training job in a worker thread cannot be interrupted) is
  cut short: the child processes are stopped and the process exits with
  ``128 + signal``. A second signal does the same at once.
- A watcher process (its own session, so a terminal's Ctrl-C does not reach it) records the
  process tree of the command every :data:`WATCH_SECONDS`; when the command dies, however it
  dies, it stops every process of that tree that is still there. Dask's worker processes and
  the servers a command starts (``deft ui``'s MLflow server) go with it.

The local Prefect server (:mod:`pipelines.runtime.prefect_server`) is shared by later commands and
is left running; it stops itself when idle.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from types import FrameType
from typing import TYPE_CHECKING, NoReturn

if TYPE_CHECKING:
    import psutil

GRACE_SECONDS = 2.0
WATCH_SECONDS = 0.2
STOP_SECONDS = 1.0
"""How long a stopped process has between SIGTERM and SIGKILL."""

_interrupted: int | None = None
_handed_on: int | None = None
"""The SIGTERM that Prefect's bridge counted and will hand on to :func:`_on_signal`."""


def interrupted() -> int | None:
    """The signal that interrupted this process, if any."""
    return _interrupted


def _spared() -> set[int]:
    """The shared Prefect server, and this process' watcher (it cleans up after us)."""
    from pipelines.runtime.prefect_server import read_state

    state = read_state()
    return ({state.pid} if state is not None else set()) | set(_watcher_pids)


def _running(process: psutil.Process) -> bool:
    """Neither gone nor a zombie (a dead process whose parent has not reaped it yet; where
    the init process does not reap orphans, it never will)."""
    import psutil

    try:
        return bool(process.is_running() and process.status() != psutil.STATUS_ZOMBIE)
    except psutil.Error:
        return False


def stop_processes(processes: list[psutil.Process], timeout: float) -> None:
    """SIGTERM, then SIGKILL for what is still running after ``timeout`` seconds."""
    import psutil

    alive = [p for p in processes if _running(p)]
    for process in alive:
        with contextlib.suppress(psutil.Error):
            process.terminate()
    deadline = time.monotonic() + timeout
    while alive and time.monotonic() < deadline:
        time.sleep(0.02)
        alive = [p for p in alive if _running(p)]
    for process in alive:
        with contextlib.suppress(psutil.Error):
            process.kill()


def stop_children(timeout: float = STOP_SECONDS) -> None:
    """Stop every descendant of this process, the shared Prefect server aside."""
    import psutil

    spared = _spared()
    children = psutil.Process().children(recursive=True)
    stop_processes([c for c in children if c.pid not in spared], timeout)


def finish(code: int | str | None) -> NoReturn:
    """Exit as the interpreter does, less its teardown of every module (0.5-0.8 s once
    Prefect and pandas are loaded): threading's shutdown first (its exit hooks, which
    tell thread pools' idle workers to stop, then the join of non-daemon threads; joining
    them without the hooks waited forever on an idle pool's worker), then the ``atexit``
    handlers (Prefect's log and event drains, logging's flush)."""
    if isinstance(code, str):  # sys.exit("message")
        print(code, file=sys.stderr)
        code = 1
    threading._shutdown()  # type: ignore[attr-defined]  # what Py_FinalizeEx calls first
    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code or 0)


def hard_exit(code: int) -> None:
    """Stop the children and leave now, whatever threads are still running."""
    # what in-process machinery says about its children dying (Dask's nanny logs each
    # killed worker with a traceback) is not news to someone who pressed Ctrl-C
    logging.disable(logging.CRITICAL)
    stop_children()
    if _interrupted is not None:
        print(f"interrupted ({signal.Signals(_interrupted).name})", file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _start_grace(signum: int) -> None:
    """Count the signal; a second one cuts the process short at once."""
    global _interrupted
    if _interrupted is not None:
        hard_exit(128 + _interrupted)
    _interrupted = signum
    timer = threading.Timer(GRACE_SECONDS, hard_exit, args=(128 + signum,))
    timer.daemon = True
    timer.start()


def _on_signal(signum: int, frame: FrameType | None) -> None:
    global _handed_on
    if _handed_on == signum:  # Prefect's bridge, handing on the signal it counted
        _handed_on = None
    else:
        _start_grace(signum)
    raise KeyboardInterrupt(signal.Signals(signum).name)


def bridge_prefect_sigterm() -> None:
    """Count SIGTERM when it arrives during a flow run too.

    Prefect's flow engine swaps in its own SIGTERM handler for the run (it raises
    ``TerminationSignal``) and hands the signal on to ours only once the run has unwound,
    which waits for the task runner to close: for Dask, 4 s and more while its workers are
    busy. Wrapping that handler starts the grace period when the signal arrives."""
    from prefect.utilities import engine

    raise_termination = engine._prefect_sigterm_handler
    if getattr(raise_termination, "deft_bridge", False):
        return

    def counted(sig_num: int, *args: object) -> NoReturn:  # Prefect's signature
        global _handed_on
        _start_grace(sig_num)
        _handed_on = sig_num
        raise_termination(sig_num, *args)

    counted.deft_bridge = True  # type: ignore[attr-defined]
    engine._prefect_sigterm_handler = counted


def install_signal_handlers() -> None:
    """SIGINT and SIGTERM interrupt the main thread, then cut the process short."""
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, _on_signal)


def start_watcher() -> subprocess.Popen[bytes]:
    """A process that stops this process' descendants once this process is gone.

    It reads a pipe that only this process holds: end of file means this process died.
    It keeps none of this process' output streams open: whoever reads them (a pipe, ``tee``)
    sees the end when this process ends, not when the watcher does.
    """
    read_end, write_end = os.pipe()
    watcher = subprocess.Popen(
        [sys.executable, "-m", "pipelines.runtime.processes", str(os.getpid())],
        stdin=read_end, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True, close_fds=True,
    )  # fmt: skip
    os.close(read_end)
    global _watch_pipe
    _watch_pipe = write_end  # open until this process ends (not inheritable: PEP 446)
    _watcher_pids.append(watcher.pid)
    return watcher


_watch_pipe: int | None = None
_watcher_pids: list[int] = []


def _watch(parent_pid: int) -> None:
    """Record ``parent_pid``'s process tree until stdin closes, then stop what is left of it."""
    import select

    import psutil

    try:
        parent = psutil.Process(parent_pid)
    except psutil.Error:
        return
    me = os.getpid()
    seen: dict[int, psutil.Process] = {}
    while True:
        try:
            for child in parent.children(recursive=True):
                if child.pid != me:
                    seen.setdefault(child.pid, child)
        except psutil.Error:
            pass
        ready, _, _ = select.select([sys.stdin], [], [], WATCH_SECONDS)
        if (ready and not os.read(sys.stdin.fileno(), 1024)) or not parent.is_running():
            break
    spared = _spared()
    # psutil checks each process' start time, so a recycled pid is never signalled
    stop_processes([p for p in seen.values() if p.pid not in spared], STOP_SECONDS)


if __name__ == "__main__":
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    _watch(int(sys.argv[1]))
