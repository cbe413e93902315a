"""Scratch files of the whole session under pytest's own base directory.

The launcher keeps its nodes' logs in a new temporary directory when it is given none, and a
launch file writes its parameters to one; a few tests take a temporary file of their own. Left in
the system's temp dir, every full run would leave a few hundred of them behind. Under pytest's
base directory they go with it (pytest keeps the last three sessions', which is also where a
failed run's logs are found). Subprocesses inherit the directory through TMPDIR."""
from __future__ import annotations

import os
import tempfile

import pytest

try:   # the property tests draw the same examples on every run (a suite that passes every
    # time); HYPOTHESIS_PROFILE=explore draws new ones, to look for new failures
    from hypothesis import settings as _hypothesis_settings
    _hypothesis_settings.register_profile("ci", derandomize=True, database=None,
                                          print_blob=True)
    _hypothesis_settings.register_profile("explore", derandomize=False, print_blob=True)
    _hypothesis_settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
except ImportError:           # hypothesis is in requirements.txt; without it those tests skip
    pass

_SAVED: dict = {}
#: the system's temp dir, for what several sessions share (stack_support.fresh_domain's locks)
SYSTEM_TMP = "HYST_ADAPTIVE_SYSTEM_TMP"


@pytest.hookimpl(trylast=True)
def pytest_configure(config):
    factory = getattr(config, "_tmp_path_factory", None)
    if factory is None:                 # pytest without its tmp_path plugin: leave it alone
        return
    scratch = factory.getbasetemp() / "scratch"
    scratch.mkdir(exist_ok=True)
    _SAVED.update(tempdir=tempfile.tempdir, TMPDIR=os.environ.get("TMPDIR"))
    # what must stay shared between sessions (the domain-id locks) keeps the system's
    if SYSTEM_TMP not in os.environ:
        os.environ[SYSTEM_TMP] = tempfile.gettempdir()
        _SAVED["set_system_tmp"] = True
    tempfile.tempdir = str(scratch)
    os.environ["TMPDIR"] = str(scratch)


def pytest_unconfigure(config):
    if not _SAVED:
        return
    tempfile.tempdir = _SAVED["tempdir"]
    if _SAVED["TMPDIR"] is None:
        os.environ.pop("TMPDIR", None)
    else:
        os.environ["TMPDIR"] = _SAVED["TMPDIR"]
    if _SAVED.get("set_system_tmp"):
        os.environ.pop(SYSTEM_TMP, None)
    _SAVED.clear()


def pytest_collection_modifyitems(config, items):
    """Tests that run a realtime loop (``realtime`` in their file name, name or parameters) are
    marked ``realtime``: with HYST_TEST_WORKERS, scripts/test runs them on their own after the
    other tests ran on the workers, so that a second worker's load never decides their timing."""
    for item in items:
        if "realtime" in item.nodeid:
            item.add_marker(pytest.mark.realtime)

