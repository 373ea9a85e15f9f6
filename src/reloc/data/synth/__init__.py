"""The rendered benchmark: procedural (or scanned-mesh) indoor RGB-D sequences with exact ground truth.

No relocalization dataset can be downloaded on the project machines, so reloc renders its own,
in the Microsoft 7-Scenes layout (read by :class:`reloc.data.readers.SevenScenes`): normal
training/validation sequences and one test sequence per capture condition of the paper's
Table IV (``normal``, ``night``, ``fast``, ``dynamic``).

Entry points:

- :func:`ensure_benchmark` ``(cfg, root=None) -> Path``: the scene folder, rendered on first use
  under ``reloc.common.paths.cache_root() / "rendered"``; its name holds a hash of the config
  (:func:`benchmark_folder` ``(cfg, root=None)`` names it without rendering);
- :func:`generate` ``(cfg, out) -> Path``: render into ``out/<name>-<hash>``;
- ``python -m reloc.data.synth [hydra overrides]``: the command line (``conf/render.yaml``).

``cfg`` is a :class:`SynthConfig` or a dict / ``DictConfig`` with its keys
(``conf/synth/default.yaml`` documents each). Names are imported on first use, so registering
:class:`SynthConfig` in Hydra's ConfigStore (``hydra_plugins.reloc_configs``) loads no renderer.
"""

from __future__ import annotations

from reloc.common.lazy import lazy_names

#: public name -> the module that defines it
_EXPORTS = {**dict.fromkeys(("CONDITIONS", "GENERATOR_VERSION", "SynthConfig"), "reloc.data.synth.config"),
            **dict.fromkeys(("Renderer", "EGL_HELP"), "reloc.data.synth.render"),
            **dict.fromkeys(("benchmark_folder", "default_root", "ensure_benchmark", "generate", "read_summary",
                             "format_summary"), "reloc.data.synth.benchmark")}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_names(__name__, _EXPORTS)
