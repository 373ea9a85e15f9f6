"""What the Hydra apps ``reloc.train``, ``reloc.evaluate``, ``reloc.predict``, ``reloc.export`` and ``reloc.reproduce`` share."""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator

__all__ = ["OutputRootCheck", "errors_logged", "task_overrides"]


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


class OutputRootCheck:
    """A Hydra callback (``hydra.callbacks`` of ``conf/train.yaml``): before Hydra creates the run's folder under
    ``paths.output_root`` (its log and config copy), check that folder can be written, and stop with one line
    naming ``paths.output_root`` and exit status 1 if not (instead of the traceback of Hydra's ``mkdir``;
    ``HYDRA_FULL_ERROR=1`` lets Hydra's own error through). Hydra turns a callback's exceptions into warnings,
    so the callback exits itself."""

    def _check(self, config) -> None:
        import sys
        from pathlib import Path

        root = (config.get("paths") or {}).get("output_root") if hasattr(config, "get") else None
        if not root or os.environ.get("HYDRA_FULL_ERROR"):
            return
        # nothing is created here (an app that writes elsewhere must not leave an empty folder): the folder, or the
        # nearest part of its path that exists, must be a directory this process may write into
        existing = Path(str(root)).expanduser().absolute()
        while not existing.exists() and existing != existing.parent:
            existing = existing.parent
        why = None
        if not existing.is_dir():
            why = f"{existing} is not a folder"
        elif not os.access(existing, os.W_OK | os.X_OK):
            why = f"{existing} is not writable"
        if why:
            print(f"paths.output_root={root}: cannot write there ({why}); set paths.output_root=/a/writable/folder",
                  file=sys.stderr, flush=True)
            raise SystemExit(1)

    def on_run_start(self, config, **kwargs) -> None:
        self._check(config)

    def on_multirun_start(self, config, **kwargs) -> None:
        self._check(config)

    def __getattr__(self, name: str):  # Hydra's other hooks (on_job_start, ...): nothing to do
        if name.startswith("on_"):
            return lambda *args, **kwargs: None
        raise AttributeError(name)
