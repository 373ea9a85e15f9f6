"""Helpers shared by the benchmark scripts: the machine line, timing, Markdown sections, ``--quick`` defaults.

Every script in ``benchmarks/`` imports this module by its file location (it puts ``benchmarks/`` on
``sys.path``), so they work as ``python benchmarks/<script>.py`` from any folder, and when another script
(``gpu_check.py``) or a test loads them with ``importlib``.

- :func:`machine`: one line naming the CPU, cores, RAM, GPU (or "no GPU") and the versions that matter
  (Python, torch and its threads, kornia, lightning, onnxruntime);
- :func:`time_calls`: median and 90th percentile of timed calls (``torch.cuda.synchronize`` on a GPU);
- :func:`write_section`: replace (or append) one ``## heading`` section of a Markdown file, atomically
  (:func:`reloc.common.atomic.write_text`), with the command, the machine line and the date;
- :func:`command_line`, :func:`apply_defaults`, :func:`parse_crop`, :func:`rendered_root`: small pieces
  every script's ``main(argv)`` uses.
"""

from __future__ import annotations

import argparse
import os
import platform
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from datetime import date
from pathlib import Path

import numpy as np
import torch

from reloc.common.atomic import write_text

BENCH_DIR = Path(__file__).resolve().parent


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what :mod:`platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def ram_gib() -> float | None:
    """Physical memory in GiB, or ``None`` where it cannot be read."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError, AttributeError):
        return None


def _version(module: str) -> str:
    try:
        mod = __import__(module)
    except ImportError:
        return f"no {module}"
    return f"{module} {getattr(mod, '__version__', '?')}"


def gpu_name() -> str:
    if not torch.cuda.is_available():
        return "no GPU"
    n = torch.cuda.device_count()
    name = torch.cuda.get_device_name(0)
    return name if n == 1 else f"{n}x {name}"


def machine() -> str:
    """CPU model, cores, RAM; the GPU or "no GPU"; Python, torch (threads), kornia, lightning, onnxruntime."""
    ram = ram_gib()
    ram_s = f", {ram:.0f} GiB RAM" if ram is not None else ""
    return (f"{cpu_model()} ({platform.machine()}), {os.cpu_count()} cores{ram_s}; {gpu_name()}; "
            f"Python {platform.python_version()}, torch {torch.__version__} ({torch.get_num_threads()} threads), "
            f"{_version('kornia')}, {_version('lightning')}, {_version('onnxruntime')}")


def time_calls(fn: Callable[[], object], runs: int, warmup: int, device: torch.device | str) -> tuple[float, float]:
    """Median and 90th percentile of ``runs`` timed calls of ``fn`` (after ``warmup`` untimed ones), in ms.

    On a CUDA ``device`` every timed call ends with ``torch.cuda.synchronize``.
    """
    device = torch.device(device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t0) * 1000.0)
    return float(np.median(times)), float(np.percentile(times, 90))


def _heading(heading: str) -> str:
    return heading if heading.startswith("## ") else f"## {heading}"


def replace_section(text: str, new: str, heading: str | None = None) -> str:
    """``text`` with its ``heading`` section (from that ``## `` line up to the next ``## `` heading) replaced by
    ``new``, or ``new`` appended when it has none. ``heading`` defaults to ``new``'s first line."""
    heading = _heading(heading if heading is not None else new.splitlines()[0]).rstrip()
    lines = text.splitlines(keepends=True)
    start = next((i for i, ln in enumerate(lines) if ln.rstrip() == heading), None)
    if start is None:
        return text.rstrip("\n") + ("\n\n" if text.strip() else "") + new
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
    tail = "".join(lines[end:])
    return "".join(lines[:start]) + new + ("\n" + tail if tail else "")


def section(heading: str, body: str, command: str, machine_line: str | None = None) -> str:
    """A ``## heading`` section: the command, the machine line and today's date, then ``body``."""
    machine_line = machine() if machine_line is None else machine_line
    return (f"{_heading(heading)}\n\n```bash\n{command}\n```\n\n"
            f"**Machine:** {machine_line}. Date: {date.today().isoformat()}.\n\n{body.strip()}\n")


def write_section(path: str | Path, heading: str, body: str, command: str) -> Path:
    """Replace (or append) the ``## heading`` section of the Markdown file ``path`` (created if missing) with
    ``body`` under the command, the machine line and the date; written atomically."""
    path = Path(path)
    old = path.read_text(encoding="utf-8") if path.is_file() else ""
    new = section(heading, body, command)
    write_text(path, replace_section(old, new, heading))
    print(f"wrote the {_heading(heading)[3:]!r} section of {path}", file=sys.stderr)
    return path


def command_line(script: str, argv: Sequence[str] | None) -> str:
    """How the script was called: ``python benchmarks/<script> <args>`` (``argv`` ``None``: ``sys.argv[1:]``)."""
    args = list(sys.argv[1:] if argv is None else argv)
    return " ".join([f"python benchmarks/{script}", *(shlex.quote(str(a)) for a in args)])


def apply_defaults(args: argparse.Namespace, full: dict, quick: dict) -> argparse.Namespace:
    """Fill every option left at ``None`` from ``quick`` (with ``--quick``) or ``full``: an option given on the
    command line always wins, so ``--quick --runs 5`` runs the quick sizes with 5 runs."""
    for key, value in (quick if getattr(args, "quick", False) else full).items():
        if getattr(args, key, None) is None:
            setattr(args, key, value)
    return args


def parse_crop(text: str) -> tuple[int, int]:
    """``"224"`` -> ``(224, 224)``; ``"96x128"`` -> ``(96, 128)`` (height x width)."""
    try:
        parts = [int(v) for v in str(text).lower().split("x")]
    except ValueError:
        parts = []
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or min(parts) < 1:
        raise argparse.ArgumentTypeError(f"crop {text!r}: expected N or HxW, e.g. 224 or 96x128")
    return parts[0], parts[1]


def crop_label(crop: tuple[int, int]) -> str:
    return str(crop[0]) if crop[0] == crop[1] else f"{crop[0]}x{crop[1]}"


def short_side_for(crop: tuple[int, int]) -> int:
    """The frames' short side a crop is taken from: ``round(c / 0.875)`` for a square crop ``c`` (112 -> 128,
    224 -> 256, the paper's), ``round(h * 7 / 6)`` for ``h x w`` (96x128 -> 112, the CPU default), widened
    where a 4:3 frame of that height would be narrower than ``w``."""
    h, w = crop
    s = round(h / 0.875) if h == w else round(h * 7 / 6)
    while round(s * 4 / 3) < w:
        s += 1
    return s


def rendered_root(small: bool = False) -> Path:
    """The rendered benchmark's scene folder (rendered and cached on first use, :func:`ensure_benchmark`):
    ``conf/synth/default.yaml``, or with ``small`` the smoke experiment's 160x120 one (80 training frames,
    renders in seconds: what the ``--quick`` runs use)."""
    from omegaconf import OmegaConf

    from reloc.data.synth import ensure_benchmark
    from reloc.common.paths import CONF_DIR

    cfg = OmegaConf.load(CONF_DIR / "synth" / "default.yaml")
    cfg.pop("defaults")  # the schema it extends: SynthConfig itself (ensure_benchmark checks against it)
    if small:
        smoke = OmegaConf.load(CONF_DIR / "experiment" / "smoke.yaml")
        cfg = OmegaConf.merge(cfg, smoke.data.synth)
    return ensure_benchmark(cfg)


def print_header(title: str, baseline: str) -> str:
    """Print the machine line and the baseline a script compares against (stderr stays free for progress)."""
    line = machine()
    print(f"{title}\nMachine: {line}\nBaseline: {baseline}\n", flush=True)
    return line
