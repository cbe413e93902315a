"""PNG figures from recordings: the paper's Figs. 1-6 equivalents, estimates, V(t); overlays."""
from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from hyst_adaptive.analysis.plots import mark_faults, plot_run  # noqa: E402

__all__ = ["plot_recording", "plot_lyapunov", "plot_overlays", "plot_links"]

_CAPTIONS = {
    "tracking_error.png": "Tracking error z1 (paper Fig. 1 / Fig. 4)",
    "commands.png": "Actuator inputs u_ci (paper Fig. 2 / Fig. 5)",
    "outputs.png": "Actuator outputs u_i, hysteresis output v_i dashed (paper Fig. 3 / Fig. 6)",
    "estimates.png": "Parameter estimates",
    "lyapunov.png": "Lyapunov function (29) V(t) and W = V + int sum K z^2 (non-increasing "
                    "between failures in Theorem 1)",
    "links.png": "Communication links: true tracking error with link faults shaded, and the time "
                 "each receiver's input was stale (held / safe command)",
}


def _events(d):
    return [e for e in d.events if "kind" in e and "actuator" in e and "value" in e]


def _all_events(runs):
    """Fault events of all runs, each distinct (t, actuator, kind, value) once."""
    seen, out = set(), []
    for d in runs:
        for e in _events(d):
            key = (round(e["t"], 9), e["actuator"], e["kind"], e["value"])
            if key not in seen:
                seen.add(key)
                out.append(e)
    return out


def _broken(t, y, steps):
    """(t, y) with a NaN after each gap step, so the line is not drawn across missing samples."""
    if len(steps) == 0:
        return t, y
    return (np.insert(np.asarray(t, float), np.asarray(steps) + 1, np.nan),
            np.insert(np.asarray(y, float), np.asarray(steps) + 1, np.nan))


def plot_lyapunov(out_dir, t, trace, events=(), title="", gap_steps=()) -> Path:
    """V and W; ``gap_steps`` (indices i of t[i] -> t[i+1] gaps) are shaded, lines broken."""
    out = Path(out_dir)
    fig, axes = plt.subplots(2, 1, figsize=(7, 4.6), sharex=True)
    axes[0].plot(*_broken(t, trace.V, gap_steps), lw=1, label="V (29)")
    axes[0].set_ylabel("V")
    axes[1].plot(*_broken(t, trace.W - trace.W[0], gap_steps), lw=1, color="tab:green",
                 label="W - W(0), W = V + int sum K z^2"
                 + (" (not integrated over gaps)" if len(gap_steps) else ""))
    axes[1].set_ylabel("W - W(0)")
    for ax in axes:
        for i in gap_steps:
            ax.axvspan(t[i], t[i + 1], color="0.85", lw=0)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
        mark_faults(ax, events)
    axes[0].set_title(f"Lyapunov function {title}".strip())
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    path = out / "lyapunov.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_recording(out_dir, d, trace=None, title="") -> list[tuple[Path, str]]:
    """Figures of one run (RunData ``d``): [(png, caption)]."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    evs = _events(d)
    files = plot_run(out, d.t, d.z1, d.uc, d.u, d.v, evs, title=title, estimates=d.est,
                     estimate_names=d.estimate_names)
    if trace is not None:
        files.append(plot_lyapunov(out, d.t, trace, evs, title,
                                   getattr(d, "gap_steps", ())))
    if getattr(d.rec, "link_events", None):
        files.append(plot_links(out, d, title))
    return [(f, _CAPTIONS.get(f.name, f.name)) for f in files]


_STATE_COLOR = {"held": "tab:orange", "safe": "tab:red"}


def plot_links(out_dir, d, title="") -> Path:
    """links.png: the true tracking error with the link faults shaded, and per link the
    stretches its receiver spent held or safe (from /links/events)."""
    from hyst_adaptive.core.links import link_names, stale_intervals
    from hyst_adaptive.analysis.links import true_tracking_error
    evs = d.rec.link_events
    names = [n for n in link_names(d.m) if any(e["link"] == n for e in evs)]
    t0, t1 = float(d.t[0]), float(d.t[-1])
    fig, axes = plt.subplots(2, 1, figsize=(7, 2.6 + 0.35 * len(names)), sharex=True,
                             gridspec_kw={"height_ratios": [3, max(1, len(names))]})
    e = true_tracking_error(d)
    if e is not None:
        axes[0].plot(d.t, e, lw=1, label="x1 - y_r (plant)")
    axes[0].plot(d.t, d.z1, lw=0.8, ls="--", label="z1 (controller's view)")
    for ev in evs:
        if ev["event"] == "fault" and ev["phase"] == "start":
            end = next((x["t"] for x in evs if x["event"] == "fault" and x["phase"] == "end"
                        and x["link"] == ev["link"] and x["t"] > ev["t"]), t1)
            axes[0].axvspan(ev["t"], end, color="0.9", lw=0)
    axes[0].set_ylabel("tracking error")
    axes[0].grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(f"Communication links {title}".strip())
    for row, name in enumerate(names):
        states = [x for x in evs if x["event"] == "state" and x["link"] == name]
        for a, b, st in stale_intervals(states, t0, t1):
            axes[1].broken_barh([(a, max(b - a, 1e-4))], (row - 0.4, 0.8),
                                color=_STATE_COLOR[st], lw=0)
    axes[1].set_yticks(range(len(names)), names, fontsize=7)
    axes[1].set_ylim(-0.6, len(names) - 0.4)
    axes[1].set_xlabel("t [s]   (stale input: orange held, red safe command)")
    axes[1].grid(alpha=0.3, axis="x")
    fig.tight_layout()
    path = Path(out_dir) / "links.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_overlays(out_dir, runs, labels, traces=None) -> list[tuple[Path, str]]:
    """Overlay figures of several runs (list of RunData) with legend ``labels``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = []

    def save(fig, name, caption):
        fig.tight_layout()
        p = out / name
        fig.savefig(p, dpi=110)
        plt.close(fig)
        files.append((p, caption))

    fig, ax = plt.subplots(figsize=(7, 3.4))
    for d, lab in zip(runs, labels):
        ax.plot(d.t, d.z1, lw=0.9, label=lab)
    mark_faults(ax, _all_events(runs))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("z1")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Tracking error z1, all runs")
    save(fig, "overlay_tracking_error.png", "Overlay: tracking error z1 (Figs. 1 / 4)")

    m = max(d.m for d in runs)
    for key, name, what in (("uc", "overlay_commands.png", "u_c"),
                            ("u", "overlay_outputs.png", "u")):
        fig, axes = plt.subplots(m, 1, figsize=(7, 2.4 * m), sharex=True, squeeze=False)
        for i in range(m):
            for d, lab in zip(runs, labels):
                data = getattr(d, key)
                if i < data.shape[1]:
                    axes[i, 0].plot(d.t, data[:, i], lw=0.9, label=lab)
            axes[i, 0].set_ylabel(f"{what}{i + 1}")
            axes[i, 0].grid(alpha=0.3)
            mark_faults(axes[i, 0], _all_events(runs))
        axes[0, 0].legend(fontsize=8)
        axes[-1, 0].set_xlabel("t [s]")
        axes[0, 0].set_title(f"{what}_i, all runs")
        save(fig, name, f"Overlay: {what}_i " + ("(Figs. 2 / 5)" if key == "uc" else
                                                 "(Figs. 3 / 6)"))

    names = []
    for d in runs:
        names += [n for n in d.estimate_names if n not in names]
    fig, axes = plt.subplots(len(names), 1, figsize=(7, 1.6 * len(names)), sharex=True,
                             squeeze=False)
    for j, nm in enumerate(names):
        for d, lab in zip(runs, labels):
            if nm in d.estimate_names:
                axes[j, 0].plot(d.t, d.est[:, d.estimate_names.index(nm)], lw=0.9, label=lab)
        axes[j, 0].set_ylabel(nm, fontsize=8)
        axes[j, 0].grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    axes[0, 0].set_title("Estimates, all runs")
    axes[-1, 0].set_xlabel("t [s]")
    save(fig, "overlay_estimates.png", "Overlay: estimates")

    if traces and any(tr is not None for tr in traces):
        fig, ax = plt.subplots(figsize=(7, 3.4))
        for d, lab, tr in zip(runs, labels, traces):
            if tr is not None:
                ax.plot(*_broken(d.t, tr.V, getattr(d, "gap_steps", ())), lw=0.9, label=lab)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("V (29)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_title("Lyapunov function V(t), all runs")
        save(fig, "overlay_lyapunov.png", "Overlay: Lyapunov function V(t)")
    return files
