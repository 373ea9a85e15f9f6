"""Command line: ``python -m reloc.data.synth [hydra overrides]`` (also ``reloc-render``).

A Hydra app over ``conf/render.yaml`` (``synth`` group: ``default`` procedural room, ``replica``
mesh + trajectory). Examples::

    python -m reloc.data.synth                                   # default benchmark into the cache
    python -m reloc.data.synth synth.frames_per_sequence=50 out=/tmp/bench
    python -m reloc.data.synth synth=replica synth.mesh=/path/office0_mesh.ply synth.trajectory=/path/traj.txt

An existing scene folder for the same config is reused unless ``force=true``.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

import hydra
from omegaconf import DictConfig

from reloc.common.paths import CONF_DIR

log = logging.getLogger("reloc.data.synth")


@hydra.main(config_path=str(CONF_DIR), config_name="render", version_base="1.3")
def main(cfg: DictConfig) -> None:
    """Render (or find) the benchmark of ``cfg.synth`` under ``cfg.out`` and print a summary."""
    from reloc.data.synth.config import SynthConfig
    from reloc.data.synth.benchmark import default_root, ensure_benchmark, format_summary, generate

    start = time.perf_counter()
    force = cfg.get("force", False)
    try:
        synth = SynthConfig.coerce(cfg.synth)
        root = Path(str(cfg.out)).expanduser() if cfg.get("out") else default_root()
        reused = not force and (root / synth.folder_name() / "benchmark.json").is_file()
        folder = generate(synth, root) if force else ensure_benchmark(synth, root)
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
    print(format_summary(folder, None if reused else time.perf_counter() - start))
    if reused:
        print("  (already rendered for this config: reused; pass force=true to render again)")


if __name__ == "__main__":  # pragma: no cover
    main()
