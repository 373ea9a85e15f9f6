"""Where reloc finds its Hydra configs, sweep definitions and analysis notebook, and where it caches generated data.

All three are package data (``reloc/conf``, ``reloc/sweeps``, ``reloc/notebooks/analysis.ipynb``) found through
:mod:`importlib.resources`, so an editable install of a checkout and an installed wheel find them the same way. In a
checkout the top-level ``conf`` and ``sweeps`` link to the package's folders, and the package's notebook links to
``notebooks/analysis.ipynb``.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path


def package_data(name: str) -> Path:
    """The file or folder ``name`` inside the installed ``reloc`` package, as a path on the file system.

    Hydra reads configs from folders, so reloc must be installed as files (as pip installs it), not imported
    from a zip archive.
    """
    path = resources.files("reloc").joinpath(name)
    if not isinstance(path, Path):
        raise ImportError(f"reloc is imported from {path!r}, not from files on disk: Hydra cannot read its "
                          f"configs there; install it with pip")
    return path


#: the Hydra configs of every app (``reloc/conf``; ``conf/`` of the checkout links to it)
CONF_DIR: Path = package_data("conf")
#: the multirun sweep definitions (``reloc/sweeps``; ``sweeps/`` of the checkout links to it), on the search path
#: of reloc's apps (``hydra_plugins.reloc_configs``), so ``--config-name <sweep>`` finds them from any folder
SWEEPS_DIR: Path = package_data("sweeps")
#: the analysis notebook that ``python -m reloc.report.runs --execute`` runs when given no path (in a checkout a
#: link to ``notebooks/analysis.ipynb``, where Jupyter opens and saves it; in a wheel a copy of it)
ANALYSIS_NOTEBOOK: Path = package_data("notebooks/analysis.ipynb")


def cache_root() -> Path:
    """Cache folder for rendered benchmarks and decoded-image caches.

    ``$RELOC_CACHE`` if set, else ``$XDG_CACHE_HOME/reloc``, else ``~/.cache/reloc``.
    """
    env = os.environ.get("RELOC_CACHE")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "reloc"
