"""A write that fails after the preflight (disk full, I/O error) ends the command with a message
naming the option, the file and the errno text, and exit status 4 (campaign: 6), never a
traceback; the outputs written before it are kept (docs/analysis.md, exit statuses).

``/dev/full`` stands in for a full disk: it opens for writing, and every write to it fails with
ENOSPC. A symlink to it gives it the name an option wants (``--report r.html``).
"""
from __future__ import annotations

import contextlib
import errno
import io
import os
import subprocess
from pathlib import Path

import pytest

from hyst_adaptive.cli import main

from stack_support import CONFIG, ROOT, short_recording

HYST = str(ROOT / ".venv" / "bin" / "hyst-adaptive")
FULL = Path("/dev/full")
ENOSPC = os.strerror(errno.ENOSPC)                 # "No space left on device"

pytestmark = pytest.mark.skipif(not FULL.exists(), reason="no /dev/full on this system")


def run_cli(args) -> tuple[int, str]:
    """``main(args)`` in this process: (exit status, everything printed)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main([str(a) for a in args])
        except SystemExit as exc:          # --help
            rc = exc.code if isinstance(exc.code, int) else 2
    return rc, out.getvalue() + err.getvalue()


def _hyst(args, env=None, timeout=120):
    p = subprocess.run([HYST, *map(str, args)], capture_output=True, text=True, cwd=ROOT,
                       timeout=timeout, env=env)
    return p.returncode, p.stdout, p.stderr


def _full(tmp_path, name: str) -> Path:
    link = tmp_path / name
    link.symlink_to(FULL)
    return link


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    return short_recording(tmp_path_factory, "write_errors", 0.5)


@pytest.mark.parametrize("args", [
    ["simulate", CONFIG, "--duration", "0.2", "--quiet", "--json", FULL],
    ["simulate", CONFIG, "--duration", "0.2", "--quiet", "--out", FULL],
    ["analyze", "BAG", "--quiet", "--json", FULL],
], ids=["simulate-json", "simulate-out", "analyze-json"])
def test_a_full_disk_is_named_not_a_traceback(args, bag):
    args = [bag if a == "BAG" else a for a in args]
    option = args[args.index(FULL) - 1]
    rc, out, err = _hyst(args)
    assert rc == 4, (out, err)
    assert f"hyst-adaptive: error: {option}: cannot write /dev/full: {ENOSPC}" in err, err
    assert "Traceback" not in out + err


def test_the_recording_is_kept_when_only_the_json_fails(tmp_path):
    from hyst_adaptive.record import read_recording
    out = tmp_path / "run.mcap"
    rc, text, err = _hyst(["simulate", CONFIG, "--duration", "0.2", "--quiet", "--out", out,
                           "--json", FULL])
    assert rc == 4 and "Traceback" not in text + err, err
    assert f"--json: cannot write /dev/full: {ENOSPC}" in err
    assert f"recording      : {out}" in text
    rec = read_recording(out)
    assert rec.end["complete"] == "true" and rec["/plant/state"].count == 201


def test_report_figures_layout_and_launch_file(tmp_path, bag):
    report = _full(tmp_path, "r.html")
    rc, text = run_cli(["analyze", bag, "--quiet", "--report", report])
    assert rc == 4 and f"--report: cannot write {report}: {ENOSPC}" in text, text
    assert "Traceback" not in text
    assert (tmp_path / "r_figures" / "tracking_error.png").stat().st_size > 0   # kept
    for cmd in (["foxglove-layout", "--out", FULL], ["launch-file", CONFIG, "--out", FULL]):
        rc, text = run_cli(cmd)
        assert rc == 4 and f"--out: cannot write /dev/full: {ENOSPC}" in text, (cmd, text)


def test_figures_that_cannot_be_written(tmp_path, bag, monkeypatch):
    from matplotlib.figure import Figure

    def full(self, *a, **kw):
        raise OSError(errno.ENOSPC, ENOSPC)
    monkeypatch.setattr(Figure, "savefig", full)
    plots = tmp_path / "plots"
    rc, text = run_cli(["simulate", CONFIG, "--duration", "0.2", "--quiet", "--plots", plots])
    assert rc == 4 and f"--plots: cannot write {plots}: {ENOSPC}" in text, text
    rc, text = run_cli(["analyze", bag, "--quiet", "--plots", plots])
    assert rc == 4 and f"--plots: cannot write {plots}: {ENOSPC}" in text, text
    assert "Traceback" not in text


@pytest.mark.timeout(180)
def test_launch_json_on_a_full_disk_keeps_the_recording(tmp_path):
    pytest.importorskip("rclpy")
    from hyst_adaptive.record import read_recording
    from stack_support import env_for, fresh_domain
    out = tmp_path / "run.mcap"
    rc, text, err = _hyst(["launch", CONFIG, "--composed", "--duration", "0.2", "--out", out,
                           "--json", FULL], env=env_for(fresh_domain()), timeout=170)
    assert rc == 4 and f"--json: cannot write /dev/full: {ENOSPC}" in err, (text, err)
    assert "Traceback" not in text + err
    assert read_recording(out).end["complete"] == "true"


@pytest.mark.parametrize("command", ["simulate", "analyze", "launch", "launch-file",
                                     "foxglove-layout"])
def test_the_status_is_in_every_help(command):
    rc, text = run_cli([command, "--help"])
    assert rc == 0 and "; 4 " in " ".join(text.split()), text
