"""What the Hydra apps ``reloc.evaluate``, ``reloc.predict``, ``reloc.export`` and ``reloc.reproduce`` share."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator

__all__ = ["errors_logged", "task_overrides"]


def task_overrides() -> list[str] | None:
    """The command line's overrides of the running Hydra app; ``None`` outside ``hydra.main`` (a config composed
    by a test or a notebook)."""
    from hydra.core.hydra_config import HydraConfig

    try:
        return list(HydraConfig.get().overrides.task)
    except ValueError:  # not started by Hydra's main
        return None


@contextlib.contextmanager
def errors_logged(log: logging.Logger, *expected: type[BaseException]) -> Iterator[None]:
    """Log the message of an ``expected`` error (a bad key, file or checkpoint, named in its message) to the app's
    log, then let it propagate: the message is the last line of the run's log, not only in a traceback."""
    try:
        yield
    except expected as e:
        log.error("%s", e)
        raise
