"""``hyst-adaptive``: the command line. Argument parsing and printing only; every subcommand
calls the layers below it directly (core, record, analysis, stack)."""
from hyst_adaptive.cli.app import main

__all__ = ["main"]
