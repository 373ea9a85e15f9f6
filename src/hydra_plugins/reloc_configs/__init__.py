"""reloc's typed configs, registered in Hydra's ConfigStore when Hydra starts.

Hydra imports every module of the ``hydra_plugins`` namespace package before it composes a config, so this module
stores the schemas that ``conf/`` extends (``synth/schema``, ``table/schema``, ``evaluate_options``, ...) for every
composition: the apps, ``reloc.reproduce``'s runs and the tests, with nothing for ``import reloc`` to load.
"""

from reloc.common import options as _options  # noqa: F401  (evaluate_options, predict_options, export_options)
from reloc.data.synth import config as _synth_config  # noqa: F401  (synth/schema)
from reloc.report import table_config as _table_config  # noqa: F401  (table/schema)
