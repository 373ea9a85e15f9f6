"""Shared helpers with no dependency on the rest of the package: paths, atomic writes, the command line, logging, the apps' typed options."""
