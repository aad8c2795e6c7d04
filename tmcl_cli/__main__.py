"""``python -m tmcl_cli``: the ``tmcl`` command."""

import sys

from tmcl_cli import main

sys.exit(main())
