"""``python -m hsvjax``: the ``hsvjax`` command line (see :mod:`hsvjax_cli`)."""

import sys

from hsvjax_cli import main

sys.exit(main(prog="python -m hsvjax"))
