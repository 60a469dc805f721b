"""The one status enum every stage and solver reports.

Stage results carry their own diagnostics beside it (a rotation result says why its outlier loop
stopped, a distributed result which nodes it dropped), so callers compare one type everywhere:
``result.status is Status.SOLVED``.
"""

from __future__ import annotations

import enum


class Status(enum.Enum):
    """How a solver or a stage ended."""

    SOLVED = "solved"  # every stopping criterion met at the requested tolerance
    # A work limit (iteration cap, removal budget) was reached first; the iterate is returned.
    MAX_ITERATIONS = "max_iterations"
    PARTIAL = "partial"  # a result for only part of the input; the result lists what is missing
    NUMERICAL_ERROR = "numerical_error"  # the solver broke down; the result is not reliable
    # The input does not fix a unique answer (locations from the lines of a graph that is not
    # parallel rigid): the result is one of many optima, and says why.
    UNDETERMINED = "undetermined"
