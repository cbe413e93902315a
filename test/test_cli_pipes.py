"""Every command exits quietly when the reader of its output goes away (`... | head -3`).

Real processes and real pipes: the reader closes its end after the first line, the command
carries on (a recording it writes is still completed) and prints no traceback.
"""
from __future__ import annotations

import subprocess

import pytest

from stack_support import CONFIG, ROOT

HYST = str(ROOT / ".venv" / "bin" / "hyst-adaptive")


def _through_head(args: list[str], lines: int = 1, timeout: float = 120.0):
    """Run ``hyst-adaptive ARGS 2>&1 | head -LINES``; (exit status, what head printed, the
    command's stderr as the shell would show it: nothing once the pipe closed)."""
    cmd = f"'{HYST}' " + " ".join(f"'{a}'" for a in args) + f" 2>&1 | head -{lines}"
    p = subprocess.run(["bash", "-o", "pipefail", "-c", cmd], capture_output=True, text=True,
                       timeout=timeout, cwd=ROOT)
    return p.returncode, p.stdout, p.stderr


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    from hyst_adaptive.analysis.synth import short_scenario, simulate_to
    path = tmp_path_factory.mktemp("pipes") / "run.mcap"
    simulate_to(path, short_scenario(duration=1.0))
    return path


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
], ids=["help", "simulate-help", "check", "simulate", "analyze", "analyze-json",
        "inject-help", "faults-help", "launch-help"])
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
