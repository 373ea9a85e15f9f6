"""Where reloc finds its Hydra configs and where it caches generated data."""

from __future__ import annotations

import os
from pathlib import Path

_REPO_CONF = Path(__file__).resolve().parents[3] / "conf"
_PKG_CONF = Path(__file__).resolve().parents[1] / "conf"

#: the ``conf/`` folder (the source checkout's; a copy inside the package for wheel installs)
CONF_DIR: Path = _REPO_CONF if _REPO_CONF.is_dir() else _PKG_CONF


def cache_root() -> Path:
    """Cache folder for rendered benchmarks and decoded-image caches.

    ``$RELOC_CACHE`` if set, else ``$XDG_CACHE_HOME/reloc``, else ``~/.cache/reloc``.
    """
    env = os.environ.get("RELOC_CACHE")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "reloc"
