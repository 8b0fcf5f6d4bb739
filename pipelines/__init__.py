"""Deft pipelines: Prefect flows, the ``deft`` command line and reports.

Flows are thin: they call :mod:`sysid` and :mod:`policies` library code and
pass store paths (not tensors) between tasks.
"""
