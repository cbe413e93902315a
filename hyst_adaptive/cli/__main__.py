"""``python -m hyst_adaptive.cli``: the same as the ``hyst-adaptive`` command."""
import sys

from hyst_adaptive.cli.app import main

sys.exit(main())
