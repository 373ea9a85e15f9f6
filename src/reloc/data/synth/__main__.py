"""``python -m reloc.data.synth``: see :mod:`reloc.data.synth.cli`."""

from reloc.data.synth.cli import main

main()
