"""reloc's typed configs, registered in Hydra's ConfigStore when Hydra starts.

Hydra imports every module of the ``hydra_plugins`` namespace package before it composes a config, so this module
stores the schemas that ``conf/`` extends (``synth/schema``, ``table/schema``, ``evaluate_options``, ...) for every
composition: the apps, ``reloc.reproduce``'s runs and the tests, with nothing for ``import reloc`` to load. Its
:class:`RelocSweeps` puts the sweep definitions on the search path of reloc's compositions.
"""

from pathlib import Path

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin

from reloc.common import options as _options  # noqa: F401  (evaluate_options, predict_options, export_options)
from reloc.common.paths import CONF_DIR, SWEEPS_DIR
from reloc.data.synth import config as _synth_config  # noqa: F401  (synth/schema)
from reloc.report import table_config as _table_config  # noqa: F401  (table/schema)


class RelocSweeps(SearchPathPlugin):
    """Adds ``reloc/sweeps`` (:data:`reloc.common.paths.SWEEPS_DIR`) to the search path of every composition whose
    primary config folder is reloc's ``conf/``, after it, so ``python -m reloc.train -m --config-name lambda_grid``
    finds the sweep from any folder, in a checkout or an installed wheel. Other Hydra apps are left alone. Hydra
    searches these folders before ``--config-dir``'s, so a sweep file of one's own needs a name no reloc sweep has.
    """

    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        mains = [e.path.removeprefix("file://") for e in search_path.get_path() if e.provider == "main" and e.path]
        if any(Path(p).resolve() == CONF_DIR.resolve() for p in mains if "://" not in p):
            search_path.append(provider="reloc-sweeps", path=f"file://{SWEEPS_DIR}")
