"""Analysis of runs: loading a run (from a recording or from ``simulate``), control metrics
aligned to fault events, the one "bounded" verdict, the Theorem 1 check, timing, drops,
comparisons, figures and reports (docs/analysis.md). Never imports rclpy.

``hyst-adaptive analyze`` (cli/analysis.py) is the command line. Importing this package is
cheap: the submodules load numpy / sympy / matplotlib on use.
"""

__all__ = ["analyze_file", "load_run"]


def __getattr__(name):
    if name == "analyze_file":
        from hyst_adaptive.analysis.analyze import analyze_file
        return analyze_file
    if name == "load_run":
        from hyst_adaptive.analysis.run import load_run
        return load_run
    raise AttributeError(name)
