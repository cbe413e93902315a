"""PNG figures equivalent to the paper's Figs. 1-6 (matplotlib, Agg backend, no display)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_run"]


def mark_faults(ax, events):
    for ev in events:
        label = (f"a{ev['actuator']} stuck {ev['value']:g}" if ev["kind"] == "stuck"
                 else f"a{ev['actuator']} rho={ev['value']:g}")
        ax.axvline(ev["t"], color="tab:red", ls="--", lw=0.9)
        ax.annotate(label, (ev["t"], 1.0), xycoords=("data", "axes fraction"), xytext=(3, -12),
                    textcoords="offset points", color="tab:red", fontsize=8)


def plot_run(out_dir, t, z1, uc, u, v=None, events=(), title="", estimates=None,
             estimate_names=None) -> list[Path]:
    """Write tracking_error.png, commands.png, outputs.png (and estimates.png) into ``out_dir``.

    tracking_error ~ Fig. 1 / Fig. 4, commands ~ Fig. 2 / Fig. 5 (u_ci), outputs ~ Fig. 3 / Fig. 6
    (u_i, with the hysteresis output v_i dashed where it differs after a failure)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = np.asarray(t)
    uc = np.asarray(uc).reshape(len(t), -1)
    u = np.asarray(u).reshape(len(t), -1)
    m = uc.shape[1]
    files = []

    fig, ax = plt.subplots(figsize=(7, 3.2))
    ax.plot(t, z1, lw=1)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("z1 = y - y_r")
    ax.set_title(f"Tracking error {title}".strip())
    ax.grid(alpha=0.3)
    mark_faults(ax, events)
    fig.tight_layout()
    files.append(out / "tracking_error.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    for name, data, ylabel, what in (("commands", uc, "u_c", "Actuator inputs (commands)"),
                                     ("outputs", u, "u", "Actuator outputs")):
        fig, axes = plt.subplots(m, 1, figsize=(7, 2.4 * m), sharex=True, squeeze=False)
        for i in range(m):
            ax = axes[i, 0]
            ax.plot(t, data[:, i], lw=1, label=f"{ylabel}{i + 1}")
            if name == "outputs" and v is not None:
                vv = np.asarray(v).reshape(len(t), -1)[:, i]
                if not np.allclose(vv, data[:, i]):
                    ax.plot(t, vv, lw=0.8, ls="--", label=f"v{i + 1} (hysteresis output)")
            ax.set_ylabel(f"{ylabel}{i + 1}")
            ax.grid(alpha=0.3)
            ax.legend(loc="upper right", fontsize=8)
            mark_faults(ax, events)
        axes[0, 0].set_title(f"{what} {title}".strip())
        axes[-1, 0].set_xlabel("t [s]")
        fig.tight_layout()
        files.append(out / f"{name}.png")
        fig.savefig(files[-1], dpi=110)
        plt.close(fig)

    if estimates is not None:
        est = np.asarray(estimates).reshape(len(t), -1)
        names = estimate_names or [f"est{j}" for j in range(est.shape[1])]
        fig, axes = plt.subplots(len(names), 1, figsize=(7, 1.6 * len(names)), sharex=True,
                                 squeeze=False)
        for j, nm in enumerate(names):
            axes[j, 0].plot(t, est[:, j], lw=1)
            axes[j, 0].set_ylabel(nm, fontsize=8)
            axes[j, 0].grid(alpha=0.3)
            mark_faults(axes[j, 0], events)
        axes[0, 0].set_title(f"Estimates {title}".strip())
        axes[-1, 0].set_xlabel("t [s]")
        fig.tight_layout()
        files.append(out / "estimates.png")
        fig.savefig(files[-1], dpi=100)
        plt.close(fig)
    return files


def plot_recording(path, out_dir) -> list:
    """The paper's figures (as ``simulate --plots``) from a node-stack recording."""
    import numpy as np

    from hyst_adaptive.record import (TOPIC_COMMAND, TOPIC_ESTIMATES, TOPIC_TRACKING_ERROR,
                            actuator_topic, read_recording)
    rec = read_recording(path)
    z, uc, est = rec[TOPIC_TRACKING_ERROR], rec[TOPIC_COMMAND], rec[TOPIC_ESTIMATES]
    m = uc.values.shape[1]
    outs = [rec[actuator_topic(i + 1)] for i in range(m)]
    n = min([len(z.t), len(uc.t), len(est.t)] + [len(o.t) for o in outs])
    u = np.column_stack([o.values[:n, 0] for o in outs])
    v = np.column_stack([o.values[:n, 1] for o in outs])
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    name = rec.scenario_dict.get("name", "")
    return plot_run(out_dir, z.t[:n], z.values[:n, 0], uc.values[:n], u, v, rec.events,
                    title=f"({name}, node stack)", estimates=est.values[:n],
                    estimate_names=est.names)
