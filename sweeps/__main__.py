"""``python -m sweeps ...`` is ``tmcl sweep ...``."""

import sys

from tmcl.cli import main

sys.exit(main(["sweep", *sys.argv[1:]]))
