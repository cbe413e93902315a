"""Analysis of recordings (issue 4): columnar MCAP reader, control metrics aligned to fault
events, verdicts (bounded, Theorem 1 check), timing, comparisons, figures and reports.

``hyst-adaptive analyze`` (cli_analysis.py) is the command line; README.md ("Analysing recordings") the manual.
Importing this package is cheap: the submodules load numpy / sympy / matplotlib on use.
"""

__all__ = ["read_columnar", "analyze_file", "load_run"]


def __getattr__(name):
    if name == "read_columnar":
        from .reader import read_columnar
        return read_columnar
    if name in ("analyze_file", "load_run"):
        from . import core
        return getattr(core, name)
    raise AttributeError(name)
