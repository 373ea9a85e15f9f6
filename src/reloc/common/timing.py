"""Wall-clock seconds per named phase of a job (rendering, frame caching, training, validation, ...).

One :class:`PhaseClock` is shared by the code that does the work: the data module times rendering and
caching, the runner times each stage's training and test evaluation, a callback times the validation passes
inside training. Phases nest, and the time of an inner phase is not counted in the outer one, so the phases
of a job never overlap and add up to the time they cover::

    clock = PhaseClock()
    with clock.phase("training"):
        ...
        with clock.phase("validation"):   # these seconds are validation's, not training's
            ...
    before = clock.snapshot()
    ...
    clock.since(before)                   # {phase: seconds} of what ran in between
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator

__all__ = ["PhaseClock"]


class PhaseClock:
    """Exclusive seconds per phase name (see the module docstring); ``clock`` is the time source."""

    def __init__(self, clock: Callable[[], float] = time.perf_counter):
        self.clock = clock
        self.seconds: dict[str, float] = {}
        self._open: list[list] = []  # [name, when it (or its last inner phase) last started counting]

    def start(self, name: str) -> None:
        """Start counting ``name``; a phase running now stops counting until ``name`` stops."""
        if not isinstance(name, str) or not name:
            raise ValueError(f"a phase needs a name, got {name!r}")
        now = self.clock()
        if self._open:
            outer = self._open[-1]
            self.seconds[outer[0]] = self.seconds.get(outer[0], 0.0) + now - outer[1]
        self._open.append([name, now])

    def stop(self, name: str) -> float:
        """Stop counting ``name`` (the phase started last); the phase around it counts again. Returns the
        seconds ``name`` has in all."""
        if not self._open or self._open[-1][0] != name:
            running = self._open[-1][0] if self._open else None
            raise RuntimeError(f"phase {name!r} stopped while {running!r} is the phase running")
        now = self.clock()
        _, since = self._open.pop()
        self.seconds[name] = self.seconds.get(name, 0.0) + now - since
        if self._open:
            self._open[-1][1] = now
        return self.seconds[name]

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        """Count the block as ``name`` (less the phases inside it). Phases started inside it and still running when
        it ends (a callback's pair cut short by an error) stop with it."""
        self.start(name)
        depth = len(self._open)
        try:
            yield
        finally:
            while len(self._open) > depth:
                self.stop(self._open[-1][0])
            self.stop(name)

    def running(self) -> str | None:
        """The phase counting now, or ``None``."""
        return self._open[-1][0] if self._open else None

    def snapshot(self) -> dict[str, float]:
        """The seconds of every phase so far, the phases still running included up to now."""
        out = dict(self.seconds)
        if self._open:
            name, since = self._open[-1]
            out[name] = out.get(name, 0.0) + self.clock() - since
        return out

    def since(self, before: dict[str, float]) -> dict[str, float]:
        """``{phase: seconds}`` counted after ``before`` (a :meth:`snapshot`), the phases with none left out."""
        now = self.snapshot()
        return {k: v - before.get(k, 0.0) for k, v in now.items() if v - before.get(k, 0.0) > 0.0}
