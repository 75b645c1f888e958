"""``python -m rig.cli``: the same command line as ``rig``."""

from rig.cli import main

main()
