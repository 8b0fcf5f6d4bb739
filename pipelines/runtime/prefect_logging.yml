# Prefect's logging for Deft's commands (PREFECT_LOGGING_SETTINGS_PATH; `deft --debug` or
# DEFT_DEBUG=1 keeps Prefect's own). Flow- and task-run logs, tracebacks of failed runs
# included, go to the Prefect API only: the command itself says what failed, in one line.
version: 1
disable_existing_loggers: False

formatters:
  standard:
    (): prefect.logging.formatters.PrefectFormatter
    format: "%(asctime)s.%(msecs)03d | %(levelname)-7s | %(name)s - %(message)s"
    flow_run_fmt: "%(asctime)s.%(msecs)03d | %(levelname)-7s | Flow run %(flow_run_name)r - %(message)s"
    task_run_fmt: "%(asctime)s.%(msecs)03d | %(levelname)-7s | Task run %(task_run_name)r - %(message)s"
    datefmt: "%H:%M:%S"

handlers:
  console:
    level: 0
    class: prefect.logging.handlers.PrefectConsoleHandler
    formatter: standard
    stream: ext://sys.stderr
  api:
    level: 0
    class: prefect.logging.handlers.APILogHandler
  worker_api:
    level: 0
    class: prefect.logging.handlers.WorkerAPILogHandler

loggers:
  prefect:
    level: "${PREFECT_LOGGING_LEVEL}"
  prefect.extra:
    level: "${PREFECT_LOGGING_LEVEL}"
    handlers: [api]
    propagate: false
  prefect.flow_runs:
    level: NOTSET
    handlers: [api]
    propagate: false
  prefect.task_runs:
    level: NOTSET
    handlers: [api]
    propagate: false
  prefect.workers:
    level: NOTSET
    handlers: [worker_api]
  prefect.server:
    level: "${PREFECT_SERVER_LOGGING_LEVEL}"
  prefect.client:
    level: "${PREFECT_LOGGING_LEVEL}"
  prefect._internal:
    level: ERROR
    propagate: false
    handlers: [console]
  # "Still processing items" while run events drain at exit: progress, not a problem
  EventsWorker:
    level: ERROR
  uvicorn:
    level: "${PREFECT_SERVER_LOGGING_LEVEL}"
    handlers: [console]
    propagate: false
  fastapi:
    level: "${PREFECT_SERVER_LOGGING_LEVEL}"
    handlers: [console]
    propagate: false

root:
  level: WARNING
  handlers: [console]
