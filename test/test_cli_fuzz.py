"""Bad input never gives a traceback: random bytes, random YAML and mutated scenarios fed to
``check``, ``simulate`` and ``analyze`` (in-process ``hyst_adaptive.cli.main``, and a few real
processes), and random bytes and damaged recordings to ``foxglove-layout``, end with a documented
exit status (0, 2 or 3) and a message, never an exception.
Also: YAML 1.1 floats the old loader read as strings, outputs checked before the run, and the
memory estimate of ``simulate`` (docs/scenarios.md, "Numbers"; docs/analysis.md, exit status).
"""
from __future__ import annotations

import contextlib
import copy
import io
import subprocess
import tempfile
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hyst_adaptive.cli import main

from stack_support import CONFIG, ROOT

HYST = str(ROOT / ".venv" / "bin" / "hyst-adaptive")
DOCUMENTED = (0, 2, 3, 5)
BASE = yaml.safe_load(CONFIG.read_text())
WORK = Path(tempfile.mkdtemp(prefix="hyst_adaptive_fuzz_"))


def run_cli(args) -> tuple[int, str]:
    """``main(args)`` in this process: (exit status, everything printed)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main([str(a) for a in args])
        except SystemExit as exc:          # argparse (bad option) and --help/--version
            rc = exc.code if isinstance(exc.code, int) else 2
    return rc, out.getvalue() + err.getvalue()


def _file(data, suffix=".yaml") -> Path:
    fh = tempfile.NamedTemporaryFile(dir=WORK, suffix=suffix, delete=False)
    with fh:
        fh.write(data if isinstance(data, bytes) else data.encode("utf-8", "surrogatepass"))
    return Path(fh.name)


def _clean(rc: int, text: str) -> None:
    assert rc in DOCUMENTED, (rc, text[-2000:])
    assert "Traceback" not in text, text[-2000:]
    if rc == 2:
        assert "error" in text, text[-2000:]


# ----------------------------------------------------------------------------- strategies
scalars = (st.none() | st.booleans() | st.integers(-10**30, 10**30)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=30))
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4)
                      | st.dictionaries(st.text(max_size=8) | st.integers(), inner, max_size=4),
                      max_leaves=12)


def _leaves(d, prefix=()):
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _leaves(v, prefix + (k,))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield from _leaves(v, prefix + (i,))
    yield prefix


PATHS = [p for p in _leaves(BASE) if p]


@st.composite
def mutated_scenarios(draw):
    """The paper's scenario with one to three fields replaced by random values (or removed)."""
    d = copy.deepcopy(BASE)
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(PATHS))
        parent = d
        try:
            for key in path[:-1]:
                parent = parent[key]
            if draw(st.booleans()) and isinstance(parent, dict):
                parent.pop(path[-1], None)
            else:
                parent[path[-1]] = draw(values)
        except (KeyError, IndexError, TypeError):
            continue
    return d


def _yaml_text(obj) -> str:
    try:
        return yaml.safe_dump(obj, allow_unicode=True)
    except yaml.YAMLError:
        return repr(obj)


FAST = settings(max_examples=60, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# ----------------------------------------------------------------------------- check / simulate
@FAST
@given(st.binary(max_size=3000))
def test_check_random_bytes(data):
    _clean(*run_cli(["check", _file(data)]))


@FAST
@given(st.text(max_size=400))
def test_check_random_text(text):
    _clean(*run_cli(["check", _file(text)]))


@FAST
@given(values)
def test_check_random_yaml(obj):
    _clean(*run_cli(["check", _file(_yaml_text(obj))]))


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated_scenarios())
def test_check_mutated_scenarios(d):
    _clean(*run_cli(["check", _file(_yaml_text(d))]))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(mutated_scenarios(), values, st.binary(max_size=500)))
def test_simulate_bad_input(obj):
    path = _file(obj if isinstance(obj, bytes) else _yaml_text(obj))
    _clean(*run_cli(["simulate", path, "--duration", "0.05", "--quiet"]))


@pytest.mark.parametrize("text,value", [("1.0e12", 1e12), ("1e-3", 1e-3), (".5", 0.5),
                                        ("+1.5e3", 1500.0), ("-2E+2", -200.0), ("12", 12)])
def test_yaml_1_2_floats_are_numbers(text, value):
    from hyst_adaptive.core.config import yaml_load
    got = yaml_load(f"x: {text}")["x"]
    assert got == value and type(got) is type(value)


def test_float_forms_in_a_scenario(tmp_path):
    text = CONFIG.read_text().replace("dt: 0.001, duration: 20.0", "dt: 1e-3, duration: 2.0e1")
    assert "1e-3" in text
    p = tmp_path / "s.yaml"
    p.write_text(text)
    from hyst_adaptive.core.config import load_scenario
    sc = load_scenario(p)
    assert (sc.simulation.dt, sc.simulation.duration) == (1e-3, 20.0)
    p.write_text(text.replace("duration: 2.0e1", 'duration: "20"'))
    rc, out = run_cli(["check", p])
    assert rc == 2 and "simulation.duration: must be a number, got '20' (a quoted string" in out


def test_binary_scenario_is_named(tmp_path):
    from hyst_adaptive.analysis.synth import short_scenario, simulate_to
    bag = tmp_path / "r.mcap"
    simulate_to(bag, short_scenario(duration=0.05))
    head = tmp_path / "head.yaml"
    head.write_bytes(bag.read_bytes()[:2000])
    rc, out = run_cli(["check", head])
    assert rc == 2 and "not a scenario YAML file" in out and "MCAP recording" in out


def test_simulate_refuses_a_run_too_large_for_memory():
    rc, out = run_cli(["simulate", CONFIG, "--duration", "1e9", "--quiet"])
    assert rc == 2
    assert "--duration: 1e+09 s at dt = 0.001 s is 1,000,000,000,000 steps" in out
    assert "TiB of results in memory" in out


def test_memory_estimate_matches_the_arrays():
    from hyst_adaptive.core.config import load_scenario
    from hyst_adaptive.core.simulator import result_bytes, simulate
    sc = load_scenario(CONFIG).replace(duration=0.2)
    res = simulate(sc)
    held = sum(getattr(res, k).nbytes for k in ("t", "x", "r", "z", "uc", "u", "v", "estimates",
                                                "alpha", "projection"))
    assert result_bytes(sc) == held


@pytest.mark.parametrize("option", ["--out", "--json", "--plots"])
def test_simulate_checks_outputs_before_the_run(tmp_path, option):
    afile = tmp_path / "afile"
    afile.write_text("x")
    rc, out = run_cli(["simulate", CONFIG, option, afile / "x", "--quiet"])
    assert rc == 2 and f"{option}:" in out and "is not a directory" in out, out
    assert "steps/s" not in out                     # refused before the run, not after it


@pytest.mark.parametrize("option", ["--json", "--report", "--plots"])
def test_analyze_checks_outputs_before_reading(tmp_path, option):
    from hyst_adaptive.analysis.synth import short_scenario, simulate_to
    bag = tmp_path / "r.mcap"
    simulate_to(bag, short_scenario(duration=0.05))
    afile = tmp_path / "afile"
    afile.write_text("x")
    target = afile / ("x.md" if option == "--report" else "x")
    rc, out = run_cli(["analyze", bag, option, target, "--quiet"])
    assert rc == 2 and "is not a directory" in out, out


def test_launch_checks_outputs_before_any_node(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    for option in ("--json", "--plots", "--log-dir"):
        rc, out = run_cli(["launch", CONFIG, "--out", tmp_path / "o.mcap", option, afile / "x"])
        assert rc == 2 and f"{option}:" in out and "is not a directory" in out, out


# ----------------------------------------------------------------------------- analyze
@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    from hyst_adaptive.analysis.synth import short_scenario, simulate_to
    path = tmp_path_factory.mktemp("fuzz") / "r.mcap"
    simulate_to(path, short_scenario(duration=0.2))
    return path


@FAST
@given(st.binary(max_size=4000))
def test_analyze_random_bytes(data):
    _clean(*run_cli(["analyze", _file(data, ".mcap"), "--quiet"]))


@FAST
@given(st.binary(max_size=2000))
def test_analyze_mcap_magic_then_garbage(data):
    _clean(*run_cli(["analyze", _file(b"\x89MCAP0\r\n" + data, ".mcap"), "--quiet"]))


@settings(max_examples=40, deadline=None, suppress_health_check=[
    HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(st.data())
def test_analyze_damaged_recording(recording, data):
    """A real recording cut, or with bytes overwritten, anywhere."""
    raw = bytearray(recording.read_bytes())
    if data.draw(st.booleans(), label="cut"):
        raw = raw[:data.draw(st.integers(0, len(raw)), label="at")]
    else:
        for _ in range(data.draw(st.integers(1, 8), label="flips")):
            at = data.draw(st.integers(0, len(raw) - 1), label="byte")
            raw[at] = data.draw(st.integers(0, 255), label="value")
    _clean(*run_cli(["analyze", _file(bytes(raw), ".mcap"), "--quiet"]))


@pytest.mark.parametrize("key", [b"dt", b"diverged_at"])
def test_analyze_garbled_metadata_number(tmp_path, recording, key):
    """A number of the metadata or end record garbled in place (found by the test above: a
    dt of '\\x00.002' raised ValueError): a clear message or a verdict, no traceback."""
    src = recording
    if key == b"diverged_at":                     # only a diverged run's end record has one
        src = tmp_path / "diverged.mcap"          # the paper-exact law diverges at 15.5 s
        assert run_cli(["simulate", CONFIG.parent / "paper_normal_sign.yaml", "--quiet",
                        "--duration", "16", "--out", src])[0] == 3
    raw = bytearray(src.read_bytes())
    at = raw.find(len(key).to_bytes(4, "little") + key)
    if at < 0:
        pytest.skip(f"no {key!r} in this recording")
    value = at + 4 + len(key) + 4                 # after the key and the value's length
    raw[value] = 0
    rc, text = run_cli(["analyze", _file(bytes(raw), ".mcap"), "--quiet"])
    _clean(rc, text)
    if key == b"dt":
        assert rc == 2 and "dt is not a number" in text, text[-2000:]


# ----------------------------------------------------------------------------- foxglove-layout
@FAST
@given(st.binary(max_size=3000))
def test_foxglove_layout_random_bytes(data):
    _clean(*run_cli(["foxglove-layout", _file(data, ".mcap")]))


def test_foxglove_layout_names_a_file_it_cannot_take_the_shape_from(tmp_path):
    """Not a scenario or a recording, or a recording cut off before its scenario: exit 2 naming
    the file, nothing written. Cut off after it (a killed recorder): the recording's own shape
    (not the paper's default), with a warning naming the truncation."""
    from hyst_adaptive.analysis.layout import foxglove_layout
    from hyst_adaptive.core.config import load_scenario
    from hyst_adaptive.core.simulator import simulate
    from hyst_adaptive.record import write_simulation
    sc = load_scenario(ROOT / "config" / "third_order.yaml").replace(duration=0.1)
    bag = write_simulation(simulate(sc), tmp_path / "third.mcap")
    raw = bag.read_bytes()
    out = tmp_path / "layout.json"
    for what, data in {"garbage": bytes(range(256)) * 8, "empty": b"",
                       "magic then garbage": b"\x89MCAP0\r\n" + bytes(range(256)),
                       "cut before its scenario": raw[:100]}.items():
        path = _file(data, ".mcap")
        rc, text = run_cli(["foxglove-layout", path, "--out", out])
        assert rc == 2 and f"hyst-adaptive: error: {path}" in text, (what, text)
        assert "Traceback" not in text and not out.exists(), (what, text)
    rc, text = run_cli(["foxglove-layout", tmp_path, "--out", out])
    assert rc == 2 and f"cannot read {tmp_path}: Is a directory" in text, text
    cut = _file(raw[:len(raw) // 2], ".mcap")
    rc, text = run_cli(["foxglove-layout", cut, "--out", out])
    assert rc == 0, text
    assert f"warning: {cut} is truncated" in text and f"n={sc.n}, m={sc.m}, p={sc.p}" in text
    assert (sc.n, sc.m) != (1, 2) and out.read_text() == foxglove_layout(sc.n, sc.m, sc.p)


# ----------------------------------------------------------------------------- real processes
@pytest.mark.parametrize("case", ["check-binary", "simulate-huge", "analyze-garbage",
                                  "simulate-plots-under-file", "foxglove-layout-garbage"])
def test_real_process_exits_2_without_traceback(tmp_path, case):
    garbage = tmp_path / "garbage.bin"
    garbage.write_bytes(bytes(range(256)) * 8)
    afile = tmp_path / "afile"
    afile.write_text("x")
    args = {"check-binary": ["check", garbage],
            "simulate-huge": ["simulate", CONFIG, "--duration", "1e9"],
            "analyze-garbage": ["analyze", garbage],
            "simulate-plots-under-file": ["simulate", CONFIG, "--plots", afile / "x"],
            "foxglove-layout-garbage": ["foxglove-layout", garbage]}[case]
    p = subprocess.run([HYST] + [str(a) for a in args], capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert "Traceback" not in p.stdout + p.stderr and "hyst-adaptive: error:" in p.stderr


def test_version_and_exit_statuses_in_every_help():
    from hyst_adaptive.cli.app import build_parser
    rc, out = run_cli(["--version"])
    assert rc == 0 and out.startswith("hyst-adaptive ") and "hyst_adaptive" in out
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name in sub.choices:
        rc, text = run_cli([name, "--version"])
        assert rc == 0 and text.startswith("hyst-adaptive "), name
        rc, text = run_cli([name, "--help"])
        assert rc == 0 and "exit status: 0 " in text, name
    rc, text = run_cli(["--help"])
    assert "exit status:" in text
