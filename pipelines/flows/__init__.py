"""Prefect flows: ingest, the benchmarks, the policy flows and the scheduled deployments;
thin, calling :mod:`sysid` and :mod:`policies` and passing store paths between tasks.
"""
