"""Where :class:`DeftModel` lived before ``pipelines/`` had subpackages.

Every logged Deft model holds a copy of its "model from code" file, and copies logged before
the move import ``pipelines.registry``; this keeps those models loadable.
"""

from pipelines.tracking.registry import DeftModel

__all__ = ["DeftModel"]
