"""``analyze`` against an independent reading of the recording.

The reference here decodes the MCAP with ``mcap_ros2`` (not hyst_adaptive's reader), takes the
scenario from the MCAP metadata as plain JSON (not hyst_adaptive.core.config), and computes every
number from its definition in docs/analysis.md with its own numpy code (not
hyst_adaptive.analysis.metrics or .lyapunov):

* tracking metrics of z1 (RMS, IAE, ISE, max |z1|, last quarter), total variation per second and
  effort of u_c, max |u_c| and |u|, final estimates, b_hat range, kappa_hat growth, fault windows
  and recovery times, on a full recording and on one whose recorder dropped messages;
* the Theorem 1 check: W = V_j + int sum K z^2 with V_j of eq. (29) (true theta, ideal kappa of
  eq. (32), D from the bound of eq. (20)) rebuilt sample by sample; its largest rise above the
  running minimum in each interval between failures equals analyze's, the check holds on a
  good run, and it reports a violation on a run whose controller is wrong (D_hat' = -eta_d |z_n|)
  and on a recording whose estimates were tampered with.
"""
from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

from hyst_adaptive.analysis.analyze import analyze_file
from hyst_adaptive.analysis.synth import drop_messages, short_scenario, simulate_to

with warnings.catch_warnings():
    warnings.simplefilter("ignore", DeprecationWarning)
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

BAND = 0.02            # analyze's default recovery band |z1| <= 0.02
T_FAULT = 2.0          # short_scenario: actuator 2 stuck at 4.5 from t = 2 s


# ----------------------------------------------------------------------------- independent reader
def read_mcap(path):
    """{topic: (stamps ns sorted unique, values, names)}, fault events, scenario dict, from the
    MCAP bytes alone (first message of each stamp, as a recorder duplicate would be ignored)."""
    series, events, meta = {}, [], {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for rec in reader.iter_metadata():
            meta[rec.name] = dict(rec.metadata)
        for _schema, channel, _message, msg in reader.iter_decoded_messages():
            topic = channel.topic
            if topic == "/faults/events":
                for st in msg.status:
                    kv = {v.key: v.value for v in st.values}
                    events.append({"t": msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9,
                                   "actuator": int(kv["actuator"]), "kind": kv["kind"],
                                   "value": float(kv["value"]), "rho": float(kv["rho"]),
                                   "u_stuck": float(kv["u_stuck"])})
            elif hasattr(msg, "position"):
                ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                series.setdefault(topic, ([], [], list(msg.name)))
                series[topic][0].append(ns)
                series[topic][1].append(list(msg.position))
    out = {}
    for topic, (ns, vals, names) in series.items():
        ns = np.array(ns, dtype=np.int64)
        order = np.argsort(ns, kind="stable")
        ns, vals = ns[order], np.array(vals, dtype=float)[order]
        keep = np.concatenate([[True], np.diff(ns) != 0])
        out[topic] = (ns[keep], vals[keep], names)
    scenario = json.loads(meta["hyst_adaptive"]["scenario"])
    return out, sorted(events, key=lambda e: e["t"]), scenario


def trapezoid(y, t):
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * (t[1:] - t[:-1])))


def last_quarter(t):
    return t >= t[-1] - 0.25 * (t[-1] - t[0])


def tv_per_s(y, t, dt):
    """sum |y_{k+1} - y_k| / time, over the steps no longer than 1.5 dt (a step across dropped
    samples counts neither its jump nor its time: docs/analysis.md, "What is computed (per
    run)", tv_uc_per_s)."""
    ok = np.diff(t) <= 1.5 * dt
    return float(np.sum(np.abs(np.diff(y))[ok]) / np.sum(np.diff(t)[ok]))


def recovery(t, z1, t0, t1):
    """Time after t0 until |z1| enters the band and stays inside up to t1; None if never."""
    sel = (t >= t0) & (t <= t1)
    tt, out = t[sel], np.abs(z1[sel]) > BAND
    if not out.any():
        return 0.0
    last = np.nonzero(out)[0][-1]
    return None if last == tt.size - 1 else float(tt[last + 1] - t0)


def independent_metrics(path):
    topics, events, sc = read_mcap(path)
    dt = sc["simulation"]["dt"]
    ns_z, z, _ = topics["/controller/tracking_error"]
    tz, z1 = ns_z * 1e-9, z[:, 0]
    ns_u, uc, _ = topics["/controller/command"]
    tu = ns_u * 1e-9
    ns_e, est, names = topics["/controller/estimates"]
    te = ns_e * 1e-9
    lz, lu, le = last_quarter(tz), last_quarter(tu), last_quarter(te)
    m = uc.shape[1]
    out = {
        "rms_z1": math.sqrt(trapezoid(z1 ** 2, tz) / (tz[-1] - tz[0])),
        "iae_z1": trapezoid(np.abs(z1), tz), "ise_z1": trapezoid(z1 ** 2, tz),
        "max_abs_z1": float(np.max(np.abs(z1))),
        "rms_z1_last25": math.sqrt(trapezoid(z1[lz] ** 2, tz[lz]) / (tz[lz][-1] - tz[lz][0])),
        "iae_z1_last25": trapezoid(np.abs(z1[lz]), tz[lz]),
        "ise_z1_last25": trapezoid(z1[lz] ** 2, tz[lz]),
        "max_abs_z1_last25": float(np.max(np.abs(z1[lz]))),
        "tv_uc_per_s": [tv_per_s(uc[:, i], tu, dt) for i in range(m)],
        "tv_uc_per_s_last25": [tv_per_s(uc[lu, i], tu[lu], dt) for i in range(m)],
        "effort_uc": [trapezoid(uc[:, i] ** 2, tu) for i in range(m)],
        "max_abs_uc": [float(np.max(np.abs(uc[:, i]))) for i in range(m)],
        "max_abs_u": [float(np.max(np.abs(topics[f"/actuator_{i + 1}/output"][1][:, 0])))
                      for i in range(m)],
        "final_estimates": dict(zip(names, est[-1].tolist())),
        "b_hat_range": [float(est[:, names.index("b_hat")].min()),
                        float(est[:, names.index("b_hat")].max())],
        "kappa_hat_growth_last25": {nm: float(est[le, j][-1] - est[le, j][0])
                                    for j, nm in enumerate(names) if nm.startswith("kappa_hat")},
    }
    t_end = tz[-1]
    bounds = [e["t"] for e in events] + [t_end]
    out["faults"] = [{"t": e["t"], "actuator": e["actuator"], "kind": e["kind"],
                      "value": e["value"], "window": [e["t"], t1],
                      "max_abs_z1_window": float(np.max(np.abs(z1[(tz >= e["t"]) & (tz <= t1)]))),
                      "recovery_time": recovery(tz, z1, e["t"], t1)}
                     for e, t1 in zip(events, bounds[1:])]
    return out


def compare(r, ref):
    """analyze's numbers vs the independent ones. rtol 1e-12: the same sums of ~2000 terms in a
    different order differ by ~1e-14 relative; max, min and last values are exact."""
    for key in ("rms_z1", "iae_z1", "ise_z1", "rms_z1_last25", "iae_z1_last25",
                "ise_z1_last25", "tv_uc_per_s", "tv_uc_per_s_last25", "effort_uc"):
        np.testing.assert_allclose(r[key], ref[key], rtol=1e-12, atol=0, err_msg=key)
    for key in ("max_abs_z1", "max_abs_z1_last25", "max_abs_uc", "max_abs_u", "b_hat_range",
                "final_estimates", "kappa_hat_growth_last25"):
        assert r[key] == ref[key], key
    assert len(r["faults"]) == len(ref["faults"]) >= 1
    for f, g in zip(r["faults"], ref["faults"]):
        assert (f["actuator"], f["kind"], f["value"]) == (g["actuator"], g["kind"], g["value"])
        np.testing.assert_allclose([f["t"], *f["window"]], [g["t"], *g["window"]], rtol=0,
                                   atol=1e-12)
        assert f["max_abs_z1_window"] == g["max_abs_z1_window"]
        assert (f["recovery_time"] is None) == (g["recovery_time"] is None)
        if g["recovery_time"] is not None:
            np.testing.assert_allclose(f["recovery_time"], g["recovery_time"], rtol=0,
                                       atol=1e-12)


# ----------------------------------------------------------------------------- runs
@pytest.fixture(scope="module")
def good(tmp_path_factory):
    d = tmp_path_factory.mktemp("independent")
    bag = d / "good.mcap"
    res = simulate_to(bag, short_scenario(duration=4.0, dt=0.002))
    return d, bag, res


def test_metrics_equal_an_independent_reading(good):
    _, bag, res = good
    r = analyze_file(bag)
    ref = independent_metrics(bag)
    compare(r, ref)
    # the run is not trivial: a kick at the fault, recovered inside the band
    assert ref["faults"][0]["max_abs_z1_window"] > BAND
    assert ref["faults"][0]["recovery_time"] is not None
    assert r["samples"] == res.samples and r["t_end"] == pytest.approx(4.0, abs=1e-12)


def test_metrics_equal_an_independent_reading_after_recorder_drops(good):
    """Drops on single topics: every 7th tracking-error message, ten consecutive commands, 1 in 5
    estimates. Each metric uses its own topic's samples; the TV of u_c skips the gap."""
    d, bag, _ = good
    lossy = drop_messages(bag, d / "lossy.mcap", {
        "/controller/tracking_error": lambda k: k % 7 == 3,
        "/controller/command": set(range(600, 610)),
        "/controller/estimates": lambda k: k % 5 == 1})
    r = analyze_file(lossy)
    assert r["drops"]["any"]
    compare(r, independent_metrics(lossy))


# ----------------------------------------------------------------------------- theorem check
def independent_W(path):
    """W = V_j + int_0^t sum K_k z_k^2 along the recording, V_j of eq. (29) from the true
    parameters in the scenario JSON; returns (t, W, [(t_start, t_end, W(T_j), max rise)])."""
    topics, events, sc = read_mcap(path)
    ns_z, z, _ = topics["/controller/tracking_error"]
    ns_e, est, names = topics["/controller/estimates"]
    assert np.array_equal(ns_z, ns_e)
    t = ns_z * 1e-9
    plant, ctrl, acts = sc["plant"], sc["controller"], sc["actuators"]
    p, m = len(plant["theta"]), len(plant["beta"])
    assert plant["disturbance"] == "0"            # |d(t)| bound below: the hysteresis part only
    D = sum(max(abs(a["v0"] - a["c"] * a["uc0"]), (a["c"] - a["B1"]) / a["alpha"]) ** 2
            for a in acts) / 2                    # eq. (20): d = sign(z_n) d̄ + d̄̄, d̄ <= this
    th_t = np.array(plant["theta"]) - est[:, :p]
    kap = est[:, p:p + m + 1]
    D_t = D - est[:, names.index("D_hat")]
    Gi = np.linalg.inv(np.array(ctrl["Gamma"]))
    Gki = np.linalg.inv(np.array(ctrl["Gamma_kappa"]))
    K = np.array(ctrl["K"])
    V = (0.5 * np.sum(z ** 2, axis=1) + 0.5 * np.einsum("ij,jk,ik->i", th_t, Gi, th_t)
         + D_t ** 2 / (2 * ctrl["eta_d"]))
    failed, bounds = {}, [0.0] + [e["t"] for e in events] + [math.inf]
    for j in range(len(bounds) - 1):
        if j:
            e = events[j - 1]
            failed[e["actuator"]] = (e["rho"], e["u_stuck"])
        rho = [failed.get(i + 1, (1.0, 0.0))[0] for i in range(m)]
        uk = [failed.get(i + 1, (1.0, 0.0))[1] for i in range(m)]
        S = sum(rho[i] * acts[i]["c"] * plant["b"][i] for i in range(m) if rho[i] > 0)
        kappa = [1.0 / S] + [-plant["b"][i] * uk[i] / S if rho[i] == 0 else 0.0
                             for i in range(m)]                                  # eq. (32)
        sel = (t >= bounds[j] - 1e-12) & (t < bounds[j + 1] - 1e-12)
        kt = np.array(kappa) - kap[sel]
        V[sel] += 0.5 * S * np.einsum("ij,jk,ik->i", kt, Gki, kt)
    q = np.sum(K * z ** 2, axis=1)
    W = V + np.concatenate([[0.0], np.cumsum(0.5 * (q[1:] + q[:-1]) * np.diff(t))])
    intervals = []
    for j in range(len(bounds) - 1):
        sel = (t >= bounds[j] - 1e-12) & (t < bounds[j + 1] - 1e-12)
        w = W[sel]
        intervals.append((bounds[j], min(bounds[j + 1], t[-1]), float(w[0]),
                          float(np.max(w - np.minimum.accumulate(w)))))
    return t, W, intervals


def assert_theorem_matches(th, ref_intervals):
    """analyze's intervals vs the independent W. W(T_j) ~ 340 to rtol 1e-12; the rise is a
    difference of two such values after a cumulative sum of ~1000 terms, so atol 1e-10
    (~2000 ulps of 340)."""
    np.testing.assert_allclose([(iv["t_start"], iv["t_end"]) for iv in th["intervals"]],
                               [(a, b) for a, b, _, _ in ref_intervals], rtol=0, atol=1e-12)
    np.testing.assert_allclose([iv["W_start"] for iv in th["intervals"]],
                               [w0 for _, _, w0, _ in ref_intervals], rtol=1e-12)
    np.testing.assert_allclose([iv["max_increase"] for iv in th["intervals"]],
                               [r for _, _, _, r in ref_intervals], rtol=0, atol=1e-10)
    for iv, (_, _, w0, _) in zip(th["intervals"], ref_intervals):
        np.testing.assert_allclose(iv["tolerance"], 1e-3 + 1e-6 * abs(w0), rtol=1e-12)


def test_theorem_check_holds_on_a_good_run(good):
    """The shipped law (tanh boundary layer, dead zone) on the Section IV failure scenario: W
    rises by at most ~1e-4 (measured 2e-6 and 1e-4) against a tolerance of 1e-3 + 1e-6 W(T_j)."""
    _, bag, _ = good
    r = analyze_file(bag)
    th = r["verdicts"]["theorem"]
    _, _, ref = independent_W(bag)
    assert th["checked"] is True
    assert_theorem_matches(th, ref)
    assert th["holds"] is True and r["theorem_holds"] is True and th["violations"] == []
    assert all(iv["within"] for iv in th["intervals"]) and len(th["intervals"]) == 2
    assert max(rise for *_, rise in ref) < 1e-3            # independently below the tolerance


def test_theorem_check_fails_when_the_controller_is_wrong(tmp_path, monkeypatch):
    """D_hat' = -eta_d |z_n| instead of +eta_d |z_n| (eq. 28): tracking is as good as with the
    right law, but D_tilde grows, W rises by ~0.06-0.09 in both intervals (measured), 50x the
    tolerance, and the check reports both."""
    from hyst_adaptive.core.controller import AdaptiveController
    right = AdaptiveController.update

    def wrong_sign_of_D_hat(self, s, dt):
        before = self.D_hat
        right(self, s, dt)
        self.D_hat = 2 * before - self.D_hat
    monkeypatch.setattr(AdaptiveController, "update", wrong_sign_of_D_hat)
    bag = tmp_path / "wrong.mcap"
    sc = short_scenario(duration=4.0, dt=0.002)
    c = sc.to_dict()["controller"]
    c["robust"]["D_max"] = None     # the projection onto [0, D_max] would clip the wrong D_hat
    res = simulate_to(bag, sc.replace(controller=c))
    monkeypatch.undo()
    assert res.diverged_at is None and np.max(np.abs(res.z[res.t > 2.5, 0])) < 0.05
    r = analyze_file(bag)
    th = r["verdicts"]["theorem"]
    _, _, ref = independent_W(bag)
    assert_theorem_matches(th, ref)
    assert th["holds"] is False and r["theorem_holds"] is False
    assert [(v["t_start"], v["t_end"]) for v in th["violations"]] == [(0.0, 2.0), (2.0, 4.0)]
    for v in th["violations"]:
        assert v["max_increase"] > 20 * v["tolerance"]
    assert r["bounded"] is True                             # the other verdicts do not see it


def test_theorem_check_fails_on_tampered_estimates(good, tmp_path):
    """theta_hat lowered by 0.3 on [2.5, 3.0) in the recording: theta_tilde ~ 2 grows, V jumps by
    ~ (2 * 2 * 0.3 + 0.09) / (2 Gamma) ~ 6 at t = 2.5 s; only the interval after the failure
    breaks, at that time."""
    import copy

    from hyst_adaptive.record import write_simulation
    _, _, res = good
    bad = copy.copy(res)
    bad.estimates = res.estimates.copy()
    sel = (res.t >= 2.5 - 1e-9) & (res.t < 3.0 - 1e-9)
    bad.estimates[sel, 0] -= 0.3
    bag = tmp_path / "tampered.mcap"
    write_simulation(bad, bag)
    th = analyze_file(bag)["verdicts"]["theorem"]
    _, _, ref = independent_W(bag)
    assert_theorem_matches(th, ref)
    assert th["holds"] is False
    (v,) = th["violations"]
    assert (v["t_start"], v["t_end"]) == (2.0, 4.0)
    assert v["t_of_max_increase"] == pytest.approx(2.5, abs=1e-9)
    assert 3.0 < v["max_increase"] < 10.0
