"""Every command exits quietly when the reader of its output goes away (`... | head -3`).

Real processes and real pipes: the reader closes its end after the first line, the command
carries on (a recording it writes is still completed) and prints no traceback.
"""
from __future__ import annotations

import subprocess

import pytest

from stack_support import CONFIG, ROOT, short_recording

HYST = str(ROOT / ".venv" / "bin" / "hyst-adaptive")


def _through_head(args: list[str], lines: int = 1, timeout: float = 120.0, env=None):
    """Run ``hyst-adaptive ARGS 2>&1 | head -LINES``; (exit status, what head printed, the
    command's stderr as the shell would show it: nothing once the pipe closed)."""
    cmd = f"'{HYST}' " + " ".join(f"'{a}'" for a in args) + f" 2>&1 | head -{lines}"
    p = subprocess.run(["bash", "-o", "pipefail", "-c", cmd], capture_output=True, text=True,
                       timeout=timeout, cwd=ROOT, env=env)
    return p.returncode, p.stdout, p.stderr


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    return short_recording(tmp_path_factory, "pipes", 1.0)


@pytest.mark.parametrize("args", [
    ["--help"],
    ["simulate", "--help"],
    ["check", str(CONFIG)],
    ["simulate", str(CONFIG), "--duration", "1"],
    ["analyze", "BAG"],
    ["analyze", "BAG", "--json", "-"],
    ["inject", "--help"],
    ["faults", "--help"],
    ["launch", "--help"],
    ["launch-file", str(CONFIG)],
    ["foxglove-layout"],
    ["foxglove-layout", "BAG"],
    ["campaign", "--help"],
    ["replay", "--help"],
], ids=["help", "simulate-help", "check", "simulate", "analyze", "analyze-json",
        "inject-help", "faults-help", "launch-help", "launch-file", "foxglove-layout",
        "foxglove-layout-bag", "campaign-help", "replay-help"])
def test_closed_pipe_is_quiet(args, bag):
    args = [str(bag) if a == "BAG" else a for a in args]
    rc, out, err = _through_head(args)
    assert rc == 0, (out, err)
    assert len(out.splitlines()) == 1
    assert "Traceback" not in out + err and "BrokenPipeError" not in out + err


def test_closed_pipe_still_completes_the_recording(tmp_path):
    from hyst_adaptive.record import read_recording
    out = tmp_path / "run.mcap"
    rc, text, err = _through_head(["simulate", str(CONFIG), "--duration", "2", "--out", str(out)])
    assert rc == 0 and "Traceback" not in text + err, (text, err)
    rec = read_recording(out)
    assert rec.end["complete"] == "true"
    assert len(rec["/plant/state"].t) == 2001


@pytest.mark.timeout(180)
def test_closed_pipe_during_a_launch(tmp_path):
    """A short composed lockstep run (0.2 s) whose output reader goes away at the first line:
    quiet, status 0, and its recording complete."""
    pytest.importorskip("rclpy")
    from hyst_adaptive.record import read_recording
    from stack_support import env_for, fresh_domain
    out = tmp_path / "run.mcap"
    rc, text, err = _through_head(["launch", str(CONFIG), "--composed", "--duration", "0.2",
                                   "--out", str(out)], timeout=170, env=env_for(fresh_domain()))
    assert rc == 0, (text, err)
    assert len(text.splitlines()) == 1
    assert "Traceback" not in text + err and "BrokenPipeError" not in text + err
    assert read_recording(out).end["complete"] == "true"
