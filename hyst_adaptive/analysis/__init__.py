"""Analysis of recordings (issue 4): columnar MCAP reader, control metrics aligned to fault
events, verdicts (bounded, Theorem 1 check), timing, comparisons, figures and reports.

``hyst-adaptive analyze`` (cli_analysis.py) is the command line; README.md ("Analysing recordings") the manual.
Importing this package is cheap: the submodules load numpy / sympy / matplotlib on use.
"""

__all__ = ["read_recording", "analyze_file", "load_run"]


def __getattr__(name):
    if name == "read_recording":
        from hyst_adaptive.record import read_recording
        return read_recording
    if name in ("analyze_file", "load_run"):
        from hyst_adaptive.analysis import core
        return getattr(core, name)
    raise AttributeError(name)
