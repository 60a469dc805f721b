"""Stage timing: ``with timer("name"):`` blocks, summed per name and logged."""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager

logger = logging.getLogger(__name__)


class StageTimer:
    """``with timer("name"):`` adds the block's seconds to ``timer.seconds["name"]`` and logs
    "stage name ... done in N s" (not with ``log=False``: the steps inside one stage, which
    the benchmarks must not read as stages of the mapper's log)."""

    def __init__(self, *, log: bool = True) -> None:
        self.seconds: dict[str, float] = {}
        self.log = log

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        yield
        seconds = time.perf_counter() - start
        self.add({name: seconds})
        if self.log:
            logger.info("stage %s ... done in %.2f s", name, seconds)

    def add(self, seconds: Mapping[str, float]) -> None:
        """Add seconds timed elsewhere (another process's timer), per name."""
        for name, value in seconds.items():
            self.seconds[name] = self.seconds.get(name, 0.0) + value
