"""``python -m capenet.data.cape``: the command line of :mod:`capenet.data.cape.cli`."""
import sys

from .cli import main

sys.exit(main())
