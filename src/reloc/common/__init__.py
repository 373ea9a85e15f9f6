from reloc.common import options as _options  # noqa: F401  (registers the apps' typed options in ConfigStore)
