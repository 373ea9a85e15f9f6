"""What the Hydra apps ``reloc.train``, ``reloc.evaluate``, ``reloc.predict``, ``reloc.export`` and ``reloc.reproduce`` share."""

from __future__ import annotations

import contextlib
import logging
import os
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


def _single_run() -> bool:
    """Whether this is one Hydra job of a plain run (not a multirun, whose sweeper must see the exception)."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.RUN


@contextlib.contextmanager
def errors_logged(log: logging.Logger, *expected: type[BaseException]) -> Iterator[None]:
    """Log the message of an ``expected`` error (a bad key, file or checkpoint, named in its message) to the app's
    log. In a plain run the app then exits with status 1 and no traceback (the message says what to fix);
    with ``HYDRA_FULL_ERROR=1``, in a multirun (the sweeper records the job's failure) and outside Hydra (a
    test, a notebook) the error propagates."""
    try:
        yield
    except expected as e:
        log.error("%s", e)
        if _single_run() and not os.environ.get("HYDRA_FULL_ERROR"):
            raise SystemExit(1) from None
        raise
