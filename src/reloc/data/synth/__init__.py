"""The rendered benchmark: procedural (or scanned-mesh) indoor RGB-D sequences with exact ground truth.

No relocalization dataset can be downloaded on the project machines, so reloc renders its own,
in the Microsoft 7-Scenes layout (read by :class:`reloc.data.readers.SevenScenes`): normal
training/validation sequences and one test sequence per capture condition of the paper's
Table IV (``normal``, ``night``, ``fast``, ``dynamic``).

Entry points:

- :func:`ensure_benchmark` ``(cfg, root=None) -> Path``: the scene folder, rendered on first use
  under ``reloc.common.paths.cache_root() / "rendered"``; its name holds a hash of the config;
- :func:`generate` ``(cfg, out) -> Path``: render into ``out/<name>-<hash>``;
- ``python -m reloc.data.synth [hydra overrides]``: the command line (``conf/render.yaml``).

``cfg`` is a :class:`SynthConfig` or a dict / ``DictConfig`` with its keys
(``conf/synth/default.yaml`` documents each).
"""

from reloc.data.synth.config import CONDITIONS, GENERATOR_VERSION, SynthConfig
from reloc.data.synth.generate import default_root, ensure_benchmark, format_summary, generate, read_summary
from reloc.data.synth.render import EGL_HELP, Renderer

__all__ = [
    "CONDITIONS",
    "GENERATOR_VERSION",
    "SynthConfig",
    "Renderer",
    "EGL_HELP",
    "default_root",
    "ensure_benchmark",
    "generate",
    "read_summary",
    "format_summary",
]
