"""reloc: RGB-D indoor camera relocalization with dual-stream CNNs (Li et al., IEEE T-ASE).

Importing the package registers its typed configs in Hydra's ConfigStore (``conf/`` extends them): the rendered
benchmark (``synth/schema``), the paper's tables (``table/schema``) and the apps' options (``evaluate_options``,
``predict_options``, ``export_options``). Every ``reloc.*`` import runs this first, so every composition sees them.
"""

__version__ = "0.1.0"

# registers the configs above (each module stores its own schema)
from reloc.common import options as _options  # noqa: E402,F401
from reloc.data.synth import config as _synth_config  # noqa: E402,F401
from reloc.report import table_config as _table_config  # noqa: E402,F401
