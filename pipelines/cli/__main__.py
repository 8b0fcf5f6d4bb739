"""``python -m pipelines.cli``: the ``deft`` script."""

from pipelines.cli import main

main()
