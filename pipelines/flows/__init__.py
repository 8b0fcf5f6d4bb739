"""Prefect flows: ingest, the benchmarks, the policy flows and the scheduled deployments;
thin, calling :mod:`sysid` and :mod:`policies` and passing store paths between tasks.
"""

from pipelines.runtime.processes import bridge_prefect_sigterm

bridge_prefect_sigterm()  # a SIGTERM during any flow run starts deft's grace period at once
