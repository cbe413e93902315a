"""The session's scratch files stay under pytest's base directory (conftest.py), and what
sessions must share (the domain-id locks) stays in the system's temp dir."""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import stack_support


def test_temporary_files_go_under_the_session_base(tmp_path_factory):
    base = tmp_path_factory.getbasetemp().resolve()
    made = Path(tempfile.mkdtemp(prefix="hyst_adaptive_launch_")).resolve()
    assert made.is_relative_to(base), (made, base)
    # a node or launcher started as a subprocess uses the same place
    out = subprocess.run([sys.executable, "-c", "import tempfile; print(tempfile.gettempdir())"],
                         capture_output=True, text=True, check=True).stdout.strip()
    assert Path(out).resolve().is_relative_to(base), (out, base)


def test_domain_locks_are_shared_by_every_session():
    system = Path(os.environ["HYST_ADAPTIVE_SYSTEM_TMP"]).resolve()
    assert stack_support._LOCKS.resolve() == system / "hyst_adaptive_test_domains"
    assert not system.is_relative_to(Path(tempfile.gettempdir()).resolve())
