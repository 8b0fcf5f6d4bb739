"""The ``deft`` command line, one module per command group."""

from __future__ import annotations

from rich.markup import escape

# each module adds its commands to the app
from pipelines.cli import bench, data, demo, models, policy, service  # noqa: F401
from pipelines.cli.common import app, errors, parse_seeds
from pipelines.runtime.config import debugging

__all__ = ["app", "main", "parse_seeds"]


def main() -> None:
    """Entry point of the ``deft`` script: Ctrl-C and SIGTERM stop it within seconds, no
    process it started outlives it (:mod:`pipelines.runtime.processes`), and an unexpected error is
    one line unless debugging (``--debug``, ``DEFT_DEBUG=1``)."""
    from pipelines.runtime import processes

    processes.install_signal_handlers()
    processes.start_watcher()
    code: int | str | None = 0
    try:
        app(prog_name="deft")  # exits with the command's status
    except SystemExit as done:
        code = done.code
    except Exception as error:
        if debugging():  # `--debug` has set it
            raise
        errors.print(
            f"[bold red]error:[/] {escape(type(error).__name__)}: {escape(str(error))} "
            "(`deft --debug ...` shows the traceback)",
            highlight=False, soft_wrap=True,
        )  # fmt: skip
        code = 1
    if (signum := processes.interrupted()) is not None:
        # a training job in a worker thread cannot be interrupted: do not wait for it
        processes.hard_exit(128 + signum)
    processes.finish(code)
