"""Fault campaigns (docs/campaigns.md): the spec and its refusals (each axis value through the
scenario's rules, zip groups), the batch engine against ``simulate`` row by row (string, null and
boolean axes; diverging and bounded runs in one group), the results directory (parquet parts,
resume, a full disk, an unreachable scheduler, a failing batch, the default workers), the
summary, the boundary (only cells that ran, tracking not judged apart), maps and the CLI.

The engine's rows are compared with ``row_from_simulation(simulate(scenario))``, which computes
every number through the analysis layer (summarize, fault_report): metrics to 1e-6 relative on
bounded runs, verdicts and fault times identical. Runs are shortened (the campaigns' own
durations are in bench/campaign.py and docs/results.md)."""
from __future__ import annotations

import copy
import errno
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import yaml

from hyst_adaptive.campaign import results as results_mod
from hyst_adaptive.campaign.engine import row_from_simulation, run_batch, structure_key
from hyst_adaptive.campaign.results import (boundary, campaign_summary, column,
                                            format_campaign_summary, plot_map, read_results)
from hyst_adaptive.campaign.runner import plan_batches, run_campaign
from hyst_adaptive.campaign.spec import CampaignSpec, format_values, load_campaign, parse_path
from hyst_adaptive.cli.app import main
from hyst_adaptive.core.config import ConfigError, Scenario, load_scenario
from hyst_adaptive.core.simulator import simulate

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config"
RTOL = 1e-6
#: columns that hold the verdicts and event times: identical, not within a tolerance
EXACT = ("bounded", "tracks", "exit_status", "complete", "growing")


def _spec(scenario="paper_stuck.yaml", axes=None, **kw) -> CampaignSpec:
    d = {"scenario": str(CONFIG / scenario),
         "axes": axes if axes is not None else [{"path": "faults[0].stuck", "name": "u_stuck", "values": [-6.0, 4.5]},
                          {"path": "faults[0].time", "name": "t_f", "values": [1.0, 2.5]}],
         "set": {"simulation.duration": 5.0}}
    d.update(kw)
    return CampaignSpec.from_dict(d)


def same_tables(a, b, drop=()) -> bool:
    """Equal column by column, NaN equal to NaN (pyarrow's equals does not say so)."""
    names = [n for n in a.schema.names if n not in drop]
    if names != [n for n in b.schema.names if n not in drop] or a.num_rows != b.num_rows:
        return False
    for n in names:
        for x, y in zip(a.column(n).to_pylist(), b.column(n).to_pylist()):
            if not (x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x)
                               and math.isnan(y))):
                return False
    return True


def assert_rows_equal(got: dict, want: dict, where: str = ""):
    """Engine row vs the simulate row: verdicts exact, numbers to RTOL on bounded runs."""
    for k in EXACT:
        assert got[k] == want[k], f"{where}{k}: engine {got[k]!r}, simulate {want[k]!r}"
    for k, v in want.items():
        if k in EXACT or k in ("engine", "batch_wall_s"):
            continue
        g = got[k]
        if not want["bounded"] and k not in ("diverged_at",) and not k.startswith("fault"):
            continue                       # a diverged run's numbers are not compared
        if isinstance(v, float) and math.isnan(v):
            assert isinstance(g, float) and math.isnan(g), f"{where}{k}: {g!r}, simulate NaN"
            continue
        np.testing.assert_allclose(g, v, rtol=RTOL, atol=1e-12, err_msg=f"{where}{k}")


# ----------------------------------------------------------------------------- spec
@pytest.mark.parametrize("path, tokens", [
    ("faults[1].stuck", ["faults", 1, "stuck"]),
    ("plant.theta[0]", ["plant", "theta", 0]),
    ("controller.robust.dead_zone", ["controller", "robust", "dead_zone"]),
    ("communication.faults[0].delay", ["communication", "faults", 0, "delay"]),
])
def test_paths_parse(path, tokens):
    assert parse_path(path, "axes[0].path") == tokens


@pytest.mark.parametrize("path, match", [
    ("plant.thta[0]", r"axes\[0\] \(plant.thta\[0\]\): path 'plant.thta\[0\]': plant has no field 'thta'"),
    ("faults[3].stuck", r"axes\[0\].*index \[3\] is out of range \(faults has 1 entries\)"),
    ("plant..theta", r"axes\[0\].path: cannot parse path"),
    ("plant.theta", r"axes\[0\].*is a whole list"),
    ("faults[0].rho", r"axes\[0\].*faults\[0\] has no field 'rho'"),
])
def test_unknown_or_bad_axis_path_is_refused(path, match):
    with pytest.raises(ConfigError, match=match):
        _spec(axes=[{"path": path, "values": [0.5]}])


def test_grid_random_product_zip_rows():
    sp = _spec(axes=[{"path": "faults[0].stuck", "name": "u", "grid": {"start": -1, "stop": 1,
                                                                        "num": 3}},
                     {"path": "plant.theta[0]", "name": "th", "random": {"low": 1, "high": 3}}],
               samples=4, seed=7)
    rows = sp.rows()
    assert len(rows) == sp.row_count() == 12
    assert [r["u"] for r in rows[:5]] == [-1.0, -1.0, -1.0, -1.0, 0.0]
    th = [r["th"] for r in rows]
    assert th[:4] == th[4:8] == th[8:]                 # the same draws for every grid cell
    assert all(1 <= v <= 3 for v in th)
    assert sp.rows() == rows                           # seeded
    z = _spec(axes=[{"path": "faults[0].stuck", "values": [1.0, 2.0]},
                    {"path": "faults[0].time", "values": [3.0, 4.0]}], combine="zip")
    assert z.rows() == [{"faults[0].stuck": 1.0, "faults[0].time": 3.0},
                        {"faults[0].stuck": 2.0, "faults[0].time": 4.0}]
    with pytest.raises(ConfigError, match="combine: zip needs axes of one length"):
        _spec(axes=[{"path": "faults[0].stuck", "values": [1.0, 2.0]},
                    {"path": "faults[0].time", "values": [3.0]}], combine="zip")


def test_zip_groups_inside_a_product():
    axes = [{"path": "controller.sign.epsilon", "name": "eps", "values": [0.1, 0.2]},
            {"path": "faults[0].stuck", "name": "u", "values": [1.0, 2.0, 3.0]},
            {"path": "faults[0].time", "name": "t", "values": [0.5, 1.0, 1.5]}]
    sp = _spec(axes=axes, zip=[["u", "t"]])
    assert sp.row_count() == 6
    assert sp.rows() == [{"eps": e, "u": u, "t": t} for e in (0.1, 0.2)
                         for u, t in ((1.0, 0.5), (2.0, 1.0), (3.0, 1.5))]
    # the group enters where its first axis is listed (first = slowest)
    sp = _spec(axes=[axes[1], axes[0], axes[2]], zip=[["t", "u"]])
    assert [(r["u"], r["t"], r["eps"]) for r in sp.rows()] == [
        (u, t, e) for u, t in ((1.0, 0.5), (2.0, 1.0), (3.0, 1.5)) for e in (0.1, 0.2)]
    assert sp.to_dict()["zip"] == [["t", "u"]]
    again = CampaignSpec.from_dict({**sp.to_dict(), "scenario": sp.scenario})
    assert again.rows() == sp.rows() and again.digest() == sp.digest()
    # with random draws: every (group entry, eps) cell gets the same draws
    sp = _spec(axes=axes + [{"path": "plant.theta[0]", "name": "th",
                             "random": {"low": 1, "high": 3}}], zip=[["u", "t"]], samples=2)
    rows = sp.rows()
    assert sp.row_count() == len(rows) == 12
    assert [r["th"] for r in rows[:2]] * 6 == [r["th"] for r in rows]
    # the spec without zip groups is written (and hashed) as before
    assert "zip" not in _spec().to_dict()
    assert _spec(zip=[]).digest() == _spec().digest()


def test_string_bool_and_null_axis_values():
    sp = _spec(axes=[{"path": "controller.sign.mode", "name": "mode", "values": ["tanh", "sat"]},
                     {"path": "controller.robust.kappa_max", "name": "kmax",
                      "values": [None, 3]},
                     {"path": "controller.delay.widen_layer", "name": "widen",
                      "values": [True, False]}])
    assert [a.kind for a in sp.axes] == ["string", "number", "bool"]
    rows = sp.rows()
    assert rows[0] == {"mode": "tanh", "kmax": None, "widen": True}
    assert format_values(rows[5]) == "mode = sat, kmax = null, widen = false"
    sc = sp.row_scenario(rows[6], 6)
    assert (sc.controller.sign.mode, sc.controller.robust.kappa_max,
            sc.controller.delay.widen_layer) == ("sat", 3.0, True)


@pytest.mark.parametrize("changes, match", [
    ({"axes": []}, "axes: a campaign needs at least one axis"),
    ({"combine": "cross"}, "combine: must be one of product, zip"),
    ({"batch_size": 0}, "batch_size: must be an integer >= 1"),
    ({"samples": 3}, "samples: only random axes are drawn"),
    ({"frobnicate": 1}, "campaign: unknown field"),
    ({"axes": [{"path": "plant.theta[0]", "random": {"low": 2, "high": 1}}], "samples": 2},
     r"axes\[0\].random: low = 2 must be below high = 1"),
    # each value through the scenario's own rules for that field
    ({"axes": [{"path": "plant.theta[0]", "values": ["a"]}]},
     r"axes\[0\] \(plant.theta\[0\]\): value 'a' \(values\[0\]\): plant.theta\[0\]: must be a "
     r"number, got 'a'"),
    ({"axes": [{"path": "controller.sign.mode", "name": "mode", "values": ["tanh", "tanhh"]}]},
     r"axes\[0\] \(mode\): value 'tanhh' \(values\[1\]\): controller.sign.mode: must be one "
     r"of sign, tanh, sat, got 'tanhh'"),
    ({"axes": [{"path": "controller.robust.dead_zone_on", "values": [True]}]},
     r"value true \(values\[0\]\): controller.robust.dead_zone_on: must be one of z_n, norm, "
     r"per_law, got True"),
    ({"axes": [{"path": "controller.delay.predictor", "values": [False, 1]}]},
     r"value 1 \(values\[1\]\): controller.delay.predictor: must be true or false, got 1"),
    ({"axes": [{"path": "faults[0].stuck", "values": [[1.0]]}]},
     r"axes\[0\].values\[0\]: an axis value must be a scalar"),
    ({"set": {"simulation.durtion": 3}}, "set.simulation.durtion.*no field 'durtion'"),
    # zip groups
    ({"zip": [["u_stuck", "nope"]]},
     r"zip\[0\]: 'nope' is not an axis name \(axes: u_stuck, t_f\)"),
    ({"zip": [["u_stuck"]]}, r"zip\[0\]: a zip group ties two or more axes"),
    ({"zip": "u_stuck"}, "zip: must be a list of groups"),
    ({"zip": [["u_stuck", "t_f"], ["t_f", "u_stuck"]]},
     r"zip\[1\]: axis t_f is also in zip\[0\]"),
    ({"zip": [["u_stuck", "t_f"]], "combine": "zip"}, "zip: combine: zip already ties every axis"),
    ({"axes": [{"path": "faults[0].stuck", "name": "u", "values": [1.0, 2.0]},
               {"path": "faults[0].time", "name": "t", "values": [1.0, 2.0, 3.0]}],
      "zip": [["u", "t"]]}, r"zip\[0\]: the axes of a zip group need one length, got u 2, t 3"),
    ({"axes": [{"path": "faults[0].stuck", "name": "u", "values": [1.0, 2.0]},
               {"path": "plant.theta[0]", "name": "th", "random": {"low": 1, "high": 2}}],
      "samples": 2, "zip": [["u", "th"]]}, r"zip\[0\]: th is a random axis"),
])
def test_bad_spec_fields_are_named(changes, match):
    with pytest.raises(ConfigError, match=match):
        _spec(**changes)


#: two partial failures: each may be total alone (rho = 0), not both (Assumption 1)
TWO_PARTIAL = {"faults": [{"actuator": 2, "time": 2.0, "rho": 0.5},
                          {"actuator": 1, "time": 3.0, "rho": 0.5}]}
BOTH_TOTAL = [{"path": "faults[0].rho", "name": "rho_a2", "values": [0.5, 0.0]},
              {"path": "faults[1].rho", "name": "rho_a1", "values": [0.5, 0.0]}]


def test_a_value_or_row_the_scenario_rules_refuse_is_named():
    # rho = 1.5 is outside [0, 1] (eq. 4): the value itself, named with its axis at load
    with pytest.raises(ConfigError, match=r"axes\[0\] \(rho_1\): value 1.5 \(values\[1\]\): "
                                          r"faults\[1\]: .*rho = 1.5 is outside \[0, 1\]"):
        _spec("third_order.yaml", axes=[{"path": "faults[1].rho", "name": "rho_1",
                                         "values": [0.5, 1.5]}])
    # a total loss of actuator 1 while actuator 2 is stuck: refused whatever the other axes
    with pytest.raises(ConfigError, match=r"axes\[0\] \(rho_a1\): value 0 \(values\[1\]\): "
                                          r"faults: 2 of 2 actuators fail totally"):
        _spec(axes=[{"path": "faults[1].rho", "name": "rho_a1", "values": [0.5, 0.0]}],
              set={"faults": [{"actuator": 2, "time": 2.0, "stuck": 4.5},
                              {"actuator": 1, "time": 3.0, "rho": 0.5}]})
    # every value is fine alone, one combination is not (every actuator stuck, Assumption 1):
    # the row, its axis values and the field
    sp = _spec(axes=BOTH_TOTAL, set=TWO_PARTIAL)
    with pytest.raises(ConfigError, match=r"row 3 \(rho_a2 = 0, rho_a1 = 0\): faults: 2 of 2 "
                                          r"actuators fail totally"):
        plan_batches(sp)


def test_a_value_refused_only_with_the_base_values_is_checked_in_its_row():
    # on the base scenario (actuator 2 lost totally) rho_a1 = 0 would lose both; every row
    # of the campaign gives actuator 2 rho = 0.5 first
    sp = _spec(axes=[{"path": "faults[0].rho", "name": "rho_a2", "values": [0.5]},
                     {"path": "faults[1].rho", "name": "rho_a1", "values": [0.0, 0.5]}],
               set={"faults": [{"actuator": 2, "time": 2.0, "rho": 0.0},
                               {"actuator": 1, "time": 3.0, "rho": 0.5}]})
    rows, batches = plan_batches(sp)
    assert rows == [{"rho_a2": 0.5, "rho_a1": 0.0}, {"rho_a2": 0.5, "rho_a1": 0.5}]


def test_cli_refuses_a_bad_spec_before_anything_runs(tmp_path, capsys):
    spec = tmp_path / "bad.yaml"
    spec.write_text(f"scenario: {CONFIG / 'third_order.yaml'}\naxes:\n"
                    "  - {path: 'faults[1].rho', values: [0.5, 1.5]}\n")
    out = tmp_path / "out"
    assert main(["campaign", str(spec), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "axes[0] (faults[1].rho): value 1.5" in err and "rho = 1.5 is outside [0, 1]" in err
    assert not out.exists()
    # a row refused while the campaign validates its rows: nothing left behind either
    spec.write_text(yaml.safe_dump({"scenario": str(CONFIG / "paper_stuck.yaml"),
                                    "axes": BOTH_TOTAL, "set": TWO_PARTIAL}))
    assert main(["campaign", str(spec), "--out", str(out), "--quiet", "--workers", "1"]) == 2
    assert "row 3 (rho_a2 = 0, rho_a1 = 0): faults: 2 of 2" in capsys.readouterr().err
    assert not out.exists()
    spec.write_text(f"scenario: {CONFIG / 'third_order.yaml'}\naxes:\n"
                    "  - {path: 'plant.thta[0]', values: [0.5]}\n")
    assert main(["campaign", str(spec), "--out", str(out), "--quiet"]) == 2
    assert "plant has no field 'thta'" in capsys.readouterr().err
    assert not out.exists()


def test_shipped_specs_load():
    paper = load_campaign(CONFIG / "campaign_paper.yaml")
    assert paper.row_count() == 441
    # as few batches as the batch size allows, of equal size
    assert [len(b.rows) for b in plan_batches(paper)[1]] == [221, 220]
    assert {r["u_stuck"] for r in paper.rows()} == set(np.linspace(-8, 8, 21).tolist())
    third = load_campaign(CONFIG / "campaign_third_order.yaml")
    assert third.row_count() == 13 * 10 * 4
    _rows, batches = plan_batches(third)
    assert sum(len(b.rows) for b in batches) == 520 and len({b.key for b in batches}) == 1


# ----------------------------------------------------------------------------- engine == simulate
def _variant_scenarios():
    """Rows of every shipped structure and the robust options, drawn at random."""
    rng = np.random.default_rng(14)
    out = []
    base = load_scenario(CONFIG / "paper_stuck.yaml").to_dict()
    for _ in range(4):
        d = copy.deepcopy(base)
        d["simulation"]["duration"] = 6.0
        d["faults"][0].update(stuck=float(rng.uniform(-8, 8)), time=float(rng.uniform(0.5, 4)))
        d["plant"]["theta"][0] = float(rng.uniform(1.0, 3.0))
        out.append(("paper_stuck", d))
    third = load_scenario(CONFIG / "third_order.yaml").to_dict()
    for _ in range(3):
        d = copy.deepcopy(third)
        d["simulation"]["duration"] = 12.0
        d["faults"][1]["rho"] = float(rng.uniform(0.05, 0.95))
        d["plant"]["b"] = [float(v) for v in rng.uniform(0.5, 1.5, 3)]
        d["plant"]["theta"][0] = float(rng.uniform(-1, 3))
        out.append(("third_order", d))
    d = load_scenario(CONFIG / "paper_stuck_sign.yaml").to_dict()
    d["simulation"]["duration"] = 4.0
    out.append(("paper_stuck_sign", d))
    d = load_scenario(CONFIG / "second_order.yaml").to_dict()
    d["simulation"]["duration"] = 5.0
    d["controller"]["robust"].update(dead_zone_on="per_law", sigma=0.01, kappa_max=3.0,
                                     sigma_switch={"sigma0": 0.5, "theta_radius": 0.5,
                                                   "kappa_radius": 0.8, "D_radius": 0.2})
    d["controller"]["sign"] = {"mode": "sat", "epsilon": 0.03}
    out.append(("second_order_robust", d))
    d = copy.deepcopy(d)
    d["controller"]["robust"]["dead_zone_on"] = "z_n"
    d["controller"]["Gamma_kappa"] = [[1.0, 0.2, 0.0], [0.2, 1.0, 0.0], [0.0, 0.0, 0.5]]
    d["controller"]["robust"]["kappa_bounds"] = None      # a box needs a diagonal gain
    d["controller"]["Gamma"] = [[5.0, 1.0], [1.0, 3.0]]  # p = 2, a full Gamma (design structure)
    d["controller"]["robust"]["theta_bounds"] = None
    out.append(("second_order_z_n", d))
    # diverges: a destabilising gain in the boundary layer (dt = 5 ms, narrow layer)
    d = copy.deepcopy(base)
    d["simulation"].update(dt=0.005, duration=10.0)
    d["controller"]["sign"]["epsilon"] = 0.0005
    d["controller"]["K"] = [150.0]
    out.append(("paper_stuck_unstable", d))
    # string, null and boolean axes: the sign realisation, a robust option on or off, a flag
    # the lockstep loop does not read; each (mode, kappa_max on) is a structure of its own
    sp = CampaignSpec.from_dict({
        "scenario": str(CONFIG / "paper_stuck.yaml"), "set": {"simulation.duration": 4.0},
        "axes": [{"path": "controller.sign.mode", "name": "mode", "values": ["sat", "sign"]},
                 {"path": "controller.robust.kappa_max", "name": "kmax", "values": [None, 2.0]},
                 {"path": "controller.delay.predictor", "name": "pred", "values": [True]}]})
    for r in sp.rows():
        out.append((f"paper_stuck_{r['mode']}_kmax_{r['kmax']}", sp.scenario_dict(r)))
    # links: the per-run fallback through simulate
    d = load_scenario(CONFIG / "paper_stuck_links.yaml").to_dict()
    d["simulation"]["duration"] = 4.0
    out.append(("paper_stuck_links", d))
    return out


VARIANTS = _variant_scenarios()


@pytest.fixture(scope="module")
def engine_rows():
    scs = []
    for name, d in VARIANTS:
        try:
            scs.append(Scenario.from_dict(d))
        except ConfigError as exc:           # the variant itself must be valid
            raise AssertionError(f"{name}: {exc}")
    return scs, run_batch(scs)


@pytest.mark.parametrize("k", range(len(VARIANTS)), ids=[f"{i}-{v[0]}" for i, v in
                                                         enumerate(VARIANTS)])
def test_engine_equals_simulate(engine_rows, k):
    scs, rows = engine_rows
    want = row_from_simulation(simulate(scs[k]))
    assert_rows_equal(rows[k], want, f"{VARIANTS[k][0]}: ")
    assert rows[k]["engine"] == ("simulate" if scs[k].comm.faults else "batch")


def test_variants_cover_verdicts_and_options(engine_rows):
    scs, rows = engine_rows
    assert any(not r["bounded"] for r in rows), "no diverging variant"
    assert any(r["tracks"] for r in rows)
    assert any(r["frozen_share_theta"] > 0 for r in rows)
    keys = {structure_key(sc) for sc in scs}
    assert len(keys) >= 6
    # a structural field swept by an axis: every value its own structure (run apart)
    swept = [structure_key(sc) for (name, _d), sc in zip(VARIANTS, scs)
             if "_kmax_" in name]
    assert len(swept) == len(set(swept)) == 4
    assert not set(swept) & {structure_key(sc) for (name, _d), sc in zip(VARIANTS, scs)
                             if name == "paper_stuck"}


def test_fault_after_the_end_and_no_fault():
    d = load_scenario(CONFIG / "third_order.yaml").to_dict()
    d["simulation"]["duration"] = 3.0
    a = copy.deepcopy(d)
    a["faults"] = []
    b = copy.deepcopy(d)
    b["faults"][1]["time"] = 50.0                      # never takes effect
    b["faults"][0]["time"] = 0.0001                    # activates at the first t_k >= t_f
    scs = [Scenario.from_dict(a), Scenario.from_dict(b)]
    rows = run_batch(scs)
    for sc, r in zip(scs, rows):
        assert_rows_equal(r, row_from_simulation(simulate(sc)))
    assert math.isnan(rows[1]["fault1_t"]) and rows[1]["fault0_t"] == pytest.approx(0.001)


def _same_row(a: dict, b: dict) -> bool:
    """Bit for bit (NaN equal to NaN), the batch's wall time aside."""
    return a.keys() == b.keys() and all(
        a[k] == b[k] or (isinstance(a[k], float) and math.isnan(a[k]) and math.isnan(b[k]))
        for k in a if k != "batch_wall_s")


def test_diverging_and_bounded_runs_in_one_group():
    """One structure (K = 150 at dt = 5 ms): the narrow boundary layers diverge (at two
    different samples), the wide ones stay bounded. A run that diverges is dropped from the
    arrays and changes nothing for the others: a bounded run's row is the row it gets alone, bit
    for bit; a diverging run stops where simulate does."""
    base = load_scenario(CONFIG / "paper_stuck.yaml").to_dict()
    scs = []
    for eps, stuck in ((0.0005, 4.5), (0.2, 4.5), (0.01, -3.0), (0.5, -3.0), (0.002, 2.0),
                       (0.3, 2.0)):
        d = copy.deepcopy(base)
        d["simulation"].update(dt=0.005, duration=10.0)
        d["controller"]["K"] = [150.0]
        d["controller"]["sign"]["epsilon"] = eps
        d["faults"][0]["stuck"] = stuck
        scs.append(Scenario.from_dict(d))
    assert len({structure_key(sc) for sc in scs}) == 1
    rows = run_batch(scs)
    assert [r["bounded"] for r in rows] == [False, True, False, True, False, True]
    assert len({r["diverged_at"] for r in rows if not r["bounded"]}) == 2
    for k, (sc, r) in enumerate(zip(scs, rows)):
        want = row_from_simulation(simulate(sc))
        if r["bounded"]:
            assert _same_row(r, run_batch([sc])[0]), f"run {k}"
        else:
            assert r["diverged_at"] == want["diverged_at"], f"run {k}"
        assert_rows_equal(r, want, f"run {k}: ")


def _table_row(t, i: int, want: dict) -> dict:
    """Row i of a results table as a dict (null numbers as NaN, as the engine gives them)."""
    got = dict(zip(t.schema.names, [c[i].as_py() for c in t.columns]))
    return {k: (float("nan") if v is None and isinstance(want.get(k), float) else v)
            for k, v in got.items()}


def test_string_bool_and_null_axes_run_in_their_own_structures(tmp_path):
    import pyarrow as pa
    sp = _spec(axes=[{"path": "controller.sign.mode", "name": "mode", "values": ["tanh", "sat"]},
                     {"path": "controller.robust.kappa_max", "name": "kmax",
                      "values": [None, 3.0]},
                     {"path": "controller.delay.widen_layer", "name": "widen",
                      "values": [True, False]}],
               set={"simulation.duration": 2.0})
    rows, batches = plan_batches(sp)
    # the mode and kappa_max on or off are structure (compiled, gated): four groups; the flag
    # (read only with a loop delay) is not
    assert [b.rows for b in batches] == [[0, 1], [2, 3], [4, 5], [6, 7]]
    assert len({b.key for b in batches}) == 4
    t = run_campaign(sp, tmp_path / "c", workers=1, progress=False)["table"]
    assert t.schema.field("mode").type == pa.string()
    assert t.schema.field("kmax").type == pa.float64()
    assert t.schema.field("widen").type == pa.bool_()
    assert t.column("mode").to_pylist() == ["tanh"] * 4 + ["sat"] * 4
    assert t.column("kmax").to_pylist()[:4] == [None, None, 3.0, 3.0]
    assert t.column("widen").to_pylist()[:2] == [True, False]
    for i, values in enumerate(rows):
        want = row_from_simulation(simulate(sp.row_scenario(values, i)))
        assert_rows_equal(_table_row(t, i, want), want, f"row {i}: ")


# ----------------------------------------------------------------------------- results directory
def test_campaign_directory_parquet_summary_and_resume(tmp_path):
    sp = _spec(batch_size=3)
    out = tmp_path / "c"
    doc = run_campaign(sp, out, workers=1, progress=False)
    t = doc.pop("table")
    assert t.num_rows == 4 and column(t, "row").tolist() == [0, 1, 2, 3]
    assert sorted(p.name for p in (out / "parts").iterdir()) == ["batch-000000.parquet",
                                                                  "batch-000001.parquet"]
    stored = json.loads((out / "campaign.json").read_text())
    assert stored["status"] == "complete" and stored["rows"] == 4
    assert stored["versions"]["pyarrow"] and stored["timing"]["run_s"] > 0
    back = read_results(out)
    assert same_tables(back, t)
    # every row equals its simulate run
    rows = sp.rows()
    for i in (0, 3):
        want = row_from_simulation(simulate(sp.row_scenario(rows[i], i)))
        assert_rows_equal(_table_row(t, i, want), want, f"row {i}: ")
    s = campaign_summary(t, stored)
    text = format_campaign_summary(s, stored)
    assert f"bounded        : {s['bounded']}/4" in text and "boundary" in text
    # another campaign into the same directory is refused; --resume with a changed spec too
    with pytest.raises(ConfigError, match="already holds a campaign"):
        run_campaign(sp, out, progress=False)
    with pytest.raises(ConfigError, match="--resume: the spec differs"):
        run_campaign(_spec(batch_size=2), out, resume=True, progress=False)
    # resume after losing a part: only that batch runs again, the table is the same
    (out / "parts" / "batch-000001.parquet").unlink()
    ran = []
    doc2 = run_campaign(sp, out, workers=1, resume=True, progress=False, on_batch=ran.append)
    assert ran == [1]
    assert same_tables(doc2.pop("table"), t, drop=("batch_wall_s",))


def test_full_disk_keeps_finished_batches_then_resume(tmp_path, monkeypatch):
    import pyarrow.parquet as pq
    sp = _spec(batch_size=1)
    out = tmp_path / "c"
    real = pq.write_table
    calls = []

    def filling(table, where, *a, **kw):
        calls.append(where)
        if len(calls) == 2:                             # the disk fills during the 2nd batch
            Path(where).write_bytes(b"PAR1 half")
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(table, where, *a, **kw)
    monkeypatch.setattr(pq, "write_table", filling)
    with pytest.raises(results_mod.CampaignWriteError, match=r"cannot write batch 1 .*no space "
                                                              r"left on device.*--resume"):
        run_campaign(sp, out, workers=1, progress=False)
    parts = sorted(p.name for p in (out / "parts").iterdir())
    assert parts == ["batch-000000.parquet"]           # finished kept, no temporary left
    assert json.loads((out / "campaign.json").read_text())["status"] == "failed"
    monkeypatch.setattr(pq, "write_table", real)
    ran = []
    t = run_campaign(sp, out, workers=1, resume=True, progress=False,
                     on_batch=ran.append)["table"]
    assert ran == [1, 2, 3] and column(t, "row").tolist() == [0, 1, 2, 3]


def test_cli_full_disk_exit_status(tmp_path, monkeypatch, capsys):
    import pyarrow.parquet as pq

    def full(table, where, *a, **kw):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(pq, "write_table", full)
    spec = tmp_path / "s.yaml"
    spec.write_text(f"scenario: {CONFIG / 'paper_stuck.yaml'}\n"
                    "axes: [{path: 'faults[0].stuck', values: [1.0]}]\n"
                    "set: {simulation.duration: 1.0}\n")
    assert main(["campaign", str(spec), "--out", str(tmp_path / "o"), "--quiet"]) == 6
    assert "no space left on device" in capsys.readouterr().err


def test_unreachable_scheduler_leaves_nothing_so_a_plain_retry_runs(tmp_path, monkeypatch):
    from hyst_adaptive.campaign import runner

    def unreachable(executor, workers, scheduler, timeout):
        raise results_mod.CampaignError(f"--scheduler {scheduler}: cannot connect to the dask "
                                        f"scheduler there (OSError: refused)")
    sp = _spec(set={"simulation.duration": 1.0})
    out = tmp_path / "c"
    with monkeypatch.context() as m:
        m.setattr(runner, "_executor_submit", unreachable)
        with pytest.raises(results_mod.CampaignError, match="cannot connect"):
            run_campaign(sp, out, scheduler="tcp://127.0.0.1:9", progress=False)
    assert not out.exists()
    doc = run_campaign(sp, out, workers=1, progress=False)          # no --resume needed
    assert doc["status"] == "complete" and doc["table"].num_rows == 4
    # a resume that cannot reach its scheduler leaves the campaign as it was
    before = (out / "campaign.json").read_text()
    (out / "parts" / "batch-000000.parquet").unlink()
    with monkeypatch.context() as m:
        m.setattr(runner, "_executor_submit", unreachable)
        with pytest.raises(results_mod.CampaignError, match="cannot connect"):
            run_campaign(sp, out, scheduler="tcp://127.0.0.1:9", resume=True, progress=False)
    assert (out / "campaign.json").read_text() == before


def test_a_failing_batch_marks_the_campaign_failed(tmp_path, monkeypatch):
    from hyst_adaptive.campaign import runner
    # two structures (sign modes): two engine calls, the second fails
    sp = _spec(axes=[{"path": "controller.sign.mode", "name": "mode", "values": ["tanh", "sat"]}],
               set={"simulation.duration": 1.0})
    out = tmp_path / "c"
    real = runner.run_batch
    calls = []

    def second_fails(scs, band):
        calls.append(len(scs))
        if len(calls) == 2:
            raise RuntimeError("the engine broke")
        return real(scs, band)
    monkeypatch.setattr(runner, "run_batch", second_fails)
    with pytest.raises(results_mod.CampaignError,
                       match="a batch failed: RuntimeError: the engine broke"):
        run_campaign(sp, out, workers=1, progress=False)
    stored = json.loads((out / "campaign.json").read_text())
    assert stored["status"] == "failed" and "the engine broke" in stored["error"]
    assert [p.name for p in (out / "parts").iterdir()] == ["batch-000000.parquet"]
    monkeypatch.setattr(runner, "run_batch", real)
    doc = run_campaign(sp, out, workers=1, resume=True, progress=False)
    assert doc["status"] == "complete" and "error" not in json.loads(
        (out / "campaign.json").read_text())


def test_this_process_runs_consecutive_batches_of_one_structure_together(tmp_path):
    from hyst_adaptive.campaign import runner
    sp = _spec(axes=[{"path": "controller.sign.mode", "name": "mode",
                      "values": ["tanh", "tanh", "sat", "tanh"]},
                     {"path": "faults[0].stuck", "name": "u", "values": [-6.0, 4.5]}],
               batch_size=1, set={"simulation.duration": 1.0})
    rows, batches = plan_batches(sp)
    units = runner.serial_units(batches)
    assert [[b.id for b in u] for u in units] == [[0, 1, 2, 3], [4, 5], [6, 7]]
    assert [[b.id for b in u] for u in runner.serial_units(batches, max_rows=3)] == [
        [0, 1, 2], [3], [4, 5], [6, 7]]
    # each batch's rows as when it runs alone, bit for bit; each still its own part
    ran = []
    t = run_campaign(sp, tmp_path / "c", workers=1, progress=False, on_batch=ran.append)["table"]
    assert ran == list(range(8))
    for b in batches:
        _bid, alone, _wall, _pid = runner.run_batch_task(
            b.id, b.rows, [sp.scenario_dict(rows[i]) for i in b.rows], sp.band)
        for r in alone:
            got = _table_row(t, r["row"], r)
            assert _same_row({k: got[k] for k in r}, r), f"row {r['row']}"


def test_default_workers_are_the_local_cores(tmp_path, monkeypatch):
    from hyst_adaptive.campaign import runner
    assert runner.default_workers() == len(os.sched_getaffinity(0))
    chosen = []
    real = runner._executor_submit

    def spy(executor, workers, scheduler, timeout):
        chosen.append((executor, workers))
        return real("serial", 1, None, timeout)      # run here: the choice is what is tested
    monkeypatch.setattr(runner, "_executor_submit", spy)
    monkeypatch.setattr(runner, "default_workers", lambda: 3)
    # a small campaign does not repay a worker's start-up: by default it runs here
    doc = run_campaign(_spec(batch_size=1, set={"simulation.duration": 1.0}),
                       tmp_path / "small", progress=False)
    assert chosen[-1] == ("serial", 1) and doc["workers"] == 1
    monkeypatch.setattr(runner, "SERIAL_MERGE_ROWS", 1)    # as if every run were a full group
    for k, (batch_size, want) in enumerate(((1, ("dask", 3)),       # 4 batches: 3 workers
                                            (2, ("dask", 2)),       # at most one per batch
                                            (4, ("serial", 1)))):   # one batch: this process
        doc = run_campaign(_spec(batch_size=batch_size, set={"simulation.duration": 1.0}),
                           tmp_path / str(k), progress=False)
        assert chosen[-1] == want and (doc["executor"], doc["workers"]) == want
    run_campaign(_spec(batch_size=1, set={"simulation.duration": 1.0}), tmp_path / "one",
                 workers=1, progress=False)
    assert chosen[-1] == ("serial", 1)


def test_boundary_and_map(tmp_path):
    import pyarrow as pa
    # a synthetic table: tracks where |u| * t <= 4
    us, ts = np.linspace(-4, 4, 5), np.array([1.0, 2.0, 3.0])
    rows = [(u, t) for u in us for t in ts]
    tracks = [abs(u) * t <= 4 for u, t in rows]
    table = pa.table({"row": list(range(len(rows))), "u": [r[0] for r in rows],
                      "t": [r[1] for r in rows], "tracks": tracks,
                      "bounded": [not (abs(u) == 4 and t == 3) for u, t in rows],
                      "diverged_at": [math.nan] * len(rows),
                      "max_abs_z1_last25": [abs(u) * t for u, t in rows],
                      "engine": ["batch"] * len(rows)})
    b = {r["value"]: r for r in boundary(table, "u", "t")}
    assert (b[-4.0]["tracks_from"], b[-4.0]["tracks_to"], b[-4.0]["tracks_count"]) == (1, 1, 1)
    assert b[0.0]["tracks_count"] == 3 and b[0.0]["contiguous"]
    png = plot_map(table, "t", "u", "max_abs_z1_last25", tmp_path / "m.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ConfigError, match="--metric: no column 'nope'"):
        plot_map(table, "t", "u", "nope", tmp_path / "m2.png")


def _verdict_table(cells):
    """A results table with the verdict columns of ``cells``: (axis values, tracks, bounded)."""
    import pyarrow as pa
    names = list(cells[0][0])
    cols = {"row": list(range(len(cells)))}
    for nm in names:
        cols[nm] = [c[0][nm] for c in cells]
    cols.update({"tracks": pa.array([c[1] for c in cells], pa.bool_()),
                 "bounded": [c[2] for c in cells], "diverged_at": [math.nan] * len(cells),
                 "max_abs_z1_last25": [0.01 * (k + 1) for k in range(len(cells))],
                 "engine": ["batch"] * len(cells)})
    return pa.table(cols), {"name": "t", "axes": names}


def test_summary_and_boundary_count_tracking_not_judged_apart():
    # u tracks for 1, not for 2, and is not judged for 3 (e.g. a link fault lasting to the end)
    table, doc = _verdict_table([({"u": 1.0, "t": 1.0}, True, True),
                                 ({"u": 1.0, "t": 2.0}, True, True),
                                 ({"u": 2.0, "t": 1.0}, False, True),
                                 ({"u": 2.0, "t": 2.0}, True, True),
                                 ({"u": 3.0, "t": 1.0}, None, True),
                                 ({"u": 3.0, "t": 2.0}, True, True)])
    s = campaign_summary(table, doc)
    assert (s["tracks"], s["not_tracking"], s["tracking_not_judged"]) == (4, 1, 1)
    b = {r["value"]: r for r in s["boundary"]["rows"]}
    assert (b[2.0]["tracks_count"], b[2.0]["not_tracking"], b[2.0]["not_judged"]) == (1, 1, 0)
    assert (b[3.0]["tracks_count"], b[3.0]["not_tracking"], b[3.0]["not_judged"]) == (1, 0, 1)
    text = format_campaign_summary(s, doc)
    assert "tracks         : 4/6  (not tracking 1, not judged 1" in text
    assert "u =        3: [2, 2]  (1/2 track, 1 not judged)" in text
    assert "u =        2: [2, 2]  (1/2 track)" in text


def test_boundary_only_over_the_cells_that_ran():
    # a zip campaign: u and t tied, one cell per u; the boundary is over u alone
    table, doc = _verdict_table([({"u": 1.0, "t": 0.5}, True, True),
                                 ({"u": 2.0, "t": 1.0}, False, True),
                                 ({"u": 3.0, "t": 1.5}, None, True)])
    s = campaign_summary(table, doc)
    b = s["boundary"]
    assert "rows" not in b and b["axis"] == "u"
    assert (b["tracks_from"], b["tracks_to"], b["tracks_count"], b["of"], b["not_judged"]) == (
        1.0, 1.0, 1, 3, 1)
    text = format_campaign_summary(s, doc)
    assert "boundary       : tracks for u in [1, 1] (1/3 values track, 1 not judged)" in text
    assert "0/3" not in text                      # no grid of cells that did not run
    # a zip group crossed with eps: the boundary of u over eps, t (tied to u) skipped
    table, doc = _verdict_table([({"u": u, "t": t, "eps": e}, u < 3 or e == 0.1, True)
                                 for u, t in ((1.0, 0.5), (2.0, 1.0), (3.0, 1.5))
                                 for e in (0.1, 0.2)])
    b = campaign_summary(table, doc)["boundary"]
    assert (b["axis"], b["over"]) == ("u", "eps")
    assert [(r["value"], r["tracks_count"], r["of"]) for r in b["rows"]] == [
        (1.0, 2, 2), (2.0, 2, 2), (3.0, 1, 2)]
    # a partial grid: a cell that did not run is not counted
    table, _doc = _verdict_table([({"u": u, "t": t}, True, True) for u in (1.0, 2.0)
                                  for t in (1.0, 2.0, 3.0) if (u, t) != (2.0, 3.0)])
    assert [(r["value"], r["tracks_count"], r["of"], r["tracks_to"])
            for r in boundary(table, "u", "t")] == [(1.0, 3, 3, 3.0), (2.0, 2, 2, 2.0)]


def test_map_marks_tracking_not_judged_apart(tmp_path, monkeypatch):
    import matplotlib.figure
    table, _doc = _verdict_table([({"u": 1.0, "mode": "tanh"}, True, True),
                                  ({"u": 1.0, "mode": "sat"}, False, False),
                                  ({"u": 2.0, "mode": "tanh"}, False, True),
                                  ({"u": 2.0, "mode": "sat"}, None, True),
                                  ({"u": 3.0, "mode": "sat"}, True, True)])
    xs, ys, _m, cells = results_mod._cells(table, "mode", "u", "max_abs_z1_last25")
    assert xs == ["sat", "tanh"] and ys == [1.0, 2.0, 3.0]
    assert cells.tolist() == [
        [results_mod.CELL_NOT_BOUNDED, results_mod.CELL_TRACKS],
        [results_mod.CELL_NOT_JUDGED, results_mod.CELL_NOT_TRACKING],
        [results_mod.CELL_TRACKS, results_mod.CELL_EMPTY]]
    seen = {}
    real = matplotlib.figure.Figure.savefig

    def spy(fig, *a, **kw):
        ax = fig.axes[0]
        seen["legend"] = [t.get_text() for t in ax.get_legend().get_texts()]
        seen["xticks"] = [t.get_text() for t in ax.get_xticklabels()]
        return real(fig, *a, **kw)
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", spy)
    png = plot_map(table, "mode", "u", "max_abs_z1_last25", tmp_path / "m.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert seen["legend"] == ["not bounded", "bounded, not tracking",
                              "bounded, tracking not judged"]
    assert seen["xticks"] == ["sat", "tanh"]


def test_cli_run_map_report_summary_rerun(tmp_path, capsys):
    spec = tmp_path / "s.yaml"
    spec.write_text(f"name: tiny\nscenario: {CONFIG / 'paper_stuck.yaml'}\n"
                    "axes:\n  - {path: 'faults[0].stuck', name: u, values: [-3.0, 3.0]}\n"
                    "  - {path: 'faults[0].time', name: tf, values: [0.5, 1.0]}\n"
                    "set: {simulation.duration: 3.0}\n")
    out = tmp_path / "o"
    assert main(["campaign", str(spec), "--out", str(out)]) == 0
    cap = capsys.readouterr()
    assert "campaign tiny: 4 runs" in cap.out and "boundary" in cap.out
    assert "runs/s" in cap.err and "eta" in cap.err                    # the progress bar
    # no --workers: one per local core, at most one per batch; one batch runs in this process
    stored = json.loads((out / "campaign.json").read_text())
    assert (stored["executor"], stored["workers"]) == ("serial", 1)
    assert (out / "report.html").read_text().startswith("<!DOCTYPE html>")
    assert main(["campaign", "map", str(out), "--x", "tf", "--y", "u", "--metric", "rms_z1",
                 "--out", str(tmp_path / "m.png")]) == 0
    assert (tmp_path / "m.png").stat().st_size > 1000
    assert main(["campaign", "map", str(out), "--x", "nope"]) == 2
    assert main(["campaign", "summary", str(out)]) == 0
    capsys.readouterr()
    for verb, name in (("map", "full.png"), ("report", "full.html")):   # a full disk (Linux)
        full = tmp_path / name
        full.symlink_to("/dev/full")
        assert main(["campaign", verb, str(out), "--out", str(full)]) == 6
        err = capsys.readouterr().err
        assert f"cannot write {full}: No space left on device" in err, err
    rec = tmp_path / "run.mcap"
    status = main(["campaign", "rerun", str(out), "3", "--out", str(rec)])
    cap = capsys.readouterr()
    table = read_results(out)
    assert status == int(column(table, "exit_status")[3])
    assert rec.exists() and (tmp_path / "run.yaml").exists()
    assert "u = 3, tf = 1" in cap.err
    assert main(["campaign", "rerun", str(out), "9", "--out", str(rec)]) == 2
    assert "the campaign has 4 rows" in capsys.readouterr().err
    assert main(["campaign", "summary", str(tmp_path)]) == 2


def test_rerun_through_the_node_stack(tmp_path, monkeypatch, capsys):
    """``campaign rerun --stack``: the row through the six-process lockstep stack gives the
    campaign's verdicts and numbers (lockstep equals simulate, docs/node_stack.md)."""
    pytest.importorskip("rclpy")
    from stack_support import isolate  # noqa: F401  (sets an unused ROS domain)
    from hyst_adaptive.analysis.run import load_run
    from hyst_adaptive.analysis.summary import summarize
    isolate(monkeypatch)
    sp = _spec(axes=[{"path": "faults[0].stuck", "name": "u", "values": [-3.0]}],
               set={"simulation.duration": 2.0})
    out = tmp_path / "c"
    table = run_campaign(sp, out, progress=False)["table"]
    rec = tmp_path / "row0.mcap"
    status = main(["campaign", "rerun", str(out), "0", "--out", str(rec), "--stack"])
    assert status == int(column(table, "exit_status")[0])
    s = summarize(load_run(rec))
    assert s["bounded"] == bool(column(table, "bounded")[0])
    np.testing.assert_allclose(s["rms_z1"], column(table, "rms_z1")[0], rtol=RTOL)
    np.testing.assert_allclose(s["max_abs_z1"], column(table, "max_abs_z1")[0], rtol=RTOL)
