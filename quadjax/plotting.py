"""Plots of flight statistics (matplotlib, imported only when a plot is made).

Every plot written to a file goes through :func:`save_figure`: the format is the path's
extension (``.png`` appended when there is none; :func:`quadjax.files.figure_path`), an existing file is refused unless
``overwrite=True``, and the write is atomic (:mod:`quadjax.files`).
"""

from __future__ import annotations

import os
from typing import Mapping

import numpy as np

from quadjax.controllers import StepStatistics
from quadjax.sim import statistics_dict


def save_figure(fig, path: str | os.PathLike, *, dpi: float = 110, overwrite: bool = False) -> str:
    """Save a matplotlib figure atomically and close it; returns the path written.

    The format is the extension (:func:`quadjax.files.figure_path`: ``.png`` when there is none).
    The figure is closed whether or not the path is accepted.
    """
    import matplotlib.pyplot as plt

    from quadjax.files import figure_path, write_atomic

    try:
        final = figure_path(path, overwrite=overwrite)
        fmt = os.path.splitext(final)[1].lower().lstrip(".")
        return write_atomic(final, lambda f: fig.savefig(f, dpi=dpi, format=fmt), overwrite=overwrite,
                            what="plot file")
    finally:
        plt.close(fig)


def _as_dict(stats: StepStatistics | Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    if isinstance(stats, StepStatistics):
        return statistics_dict(stats)
    return {k: np.asarray(v) for k, v in stats.items()}


def plot_statistics(stats: StepStatistics | Mapping[str, np.ndarray], path: str | os.PathLike | None = None,
                    title: str = "quadjax flight", *, overwrite: bool = False):
    """Position vs reference per axis, and the histories of ``|e_p|``, ``|e_v|``, ``|e_R|``, ``|e_w|``.

    ``stats`` is a :class:`StepStatistics` history or a loaded statistics npz. With ``path`` the
    figure is saved (:func:`save_figure`: format by extension, an existing file refused unless
    ``overwrite=True``) and closed, and the path written is returned; otherwise the figure is
    returned.
    """
    import matplotlib

    from quadjax.files import figure_path

    if path is not None:
        figure_path(path, overwrite=overwrite)  # refused before any plotting
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    s = _as_dict(stats)
    t = s["time"]
    fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    for i, name in enumerate("xyz"):
        ax = axes[i, 0]
        ax.plot(t, s["desired_p"][:, i], "k--", lw=1.2, label="reference")
        ax.plot(t, s["p"][:, i], lw=1.5, label="vehicle")
        ax.set_ylabel(f"{name} [m]")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="best")
    axes[0, 0].set_title("position (ENU)")
    err = [("ep", "|e_p| [m]"), ("ev", "|e_v| [m/s]")]
    for ax, (k, label) in zip(axes[:2, 1], err):
        ax.plot(t, np.linalg.norm(s[k], axis=1))
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0, 1].set_title("tracking errors")
    ax = axes[2, 1]
    ax.plot(t, np.linalg.norm(s["er"], axis=1), label="|e_R|")
    ax.plot(t, np.linalg.norm(s["ew"], axis=1), label="|e_w| [rad/s]")
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    for ax in axes[2]:
        ax.set_xlabel("time [s]")
    rms = float(np.sqrt(np.mean(np.sum(s["ep"] ** 2, axis=1))))
    fig.suptitle(f"{title}  (RMS position error {rms:.3f} m)")
    # fixed margins for this 3 x 2 grid: tight_layout measured every tick label (a third of the
    # plot's time in the tutorial example) to arrive at about the same layout
    fig.subplots_adjust(left=0.08, right=0.985, bottom=0.065, top=0.92, wspace=0.22, hspace=0.12)
    if path is None:
        return fig
    return save_figure(fig, path, dpi=110, overwrite=overwrite)


def plot_vehicles(stats: list, path: str | os.PathLike, labels: list[str] | None = None,
                  title: str = "quadjax: several vehicles", *, overwrite: bool = False) -> str:
    """Top view and altitude of several vehicles with their references, and their distance.

    Saved with :func:`save_figure`; returns the path written."""
    import matplotlib

    from quadjax.files import figure_path

    figure_path(path, overwrite=overwrite)  # refused before any plotting
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    ss = [_as_dict(s) for s in stats]
    labels = labels or [f"vehicle {i}" for i in range(len(ss))]
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8))
    for s, label in zip(ss, labels):
        line, = axes[0].plot(s["p"][:, 0], s["p"][:, 1], lw=1.5, label=label)
        axes[0].plot(s["desired_p"][:, 0], s["desired_p"][:, 1], "--", lw=1.0, color=line.get_color())
        axes[1].plot(s["time"], s["p"][:, 2], lw=1.5, color=line.get_color(), label=label)
        axes[1].plot(s["time"], s["desired_p"][:, 2], "--", lw=1.0, color=line.get_color())
    axes[0].set_xlabel("x [m]")
    axes[0].set_ylabel("y [m]")
    axes[0].set_title("top view (dashed: reference)")
    axes[0].axis("equal")
    axes[0].legend()
    axes[1].set_xlabel("time [s]")
    axes[1].set_ylabel("z [m]")
    axes[1].set_title("altitude")
    if len(ss) >= 2:
        d = np.linalg.norm(ss[0]["p"] - ss[1]["p"], axis=1)
        axes[2].plot(ss[0]["time"], d, color="k")
        axes[2].set_title(f"distance {labels[0]} - {labels[1]} (min {d.min():.2f} m)")
        axes[2].set_xlabel("time [s]")
        axes[2].set_ylabel("distance [m]")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path, dpi=110, overwrite=overwrite)


def plot_monte_carlo(result, path: str | os.PathLike, reference: np.ndarray | None = None,
                     max_paths: int = 200, title: str | None = None, *, overwrite: bool = False) -> str:
    """A Monte Carlo sweep: histograms of the RMS and max position errors, and a spaghetti plot.

    ``result`` is a :class:`quadjax.montecarlo.MonteCarloResult`. Histograms cover the evaluated
    worlds (valid, not diverged); the spaghetti plot (top view and altitude against time) draws
    up to ``max_paths`` recorded paths, successful ones in blue and failed ones in red.
    ``reference`` is a trajectory table with columns ``t, x, y, z, ...``
    (:meth:`quadjax.Trajectory.to_numpy`), drawn dashed. Saved with :func:`save_figure`;
    returns the path written.
    """
    import matplotlib

    from quadjax.files import figure_path

    figure_path(path, overwrite=overwrite)  # refused before any plotting
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    o, s = result.outcome, result.summary
    evaluated = ~np.asarray(o["diverged"], bool) & ~np.asarray(o.get("invalid", np.zeros_like(o["diverged"])), bool)
    has_paths = result.positions is not None and len(result.positions) > 0
    fig, axes = plt.subplots(2, 2, figsize=(13, 9)) if has_paths else plt.subplots(1, 2, figsize=(13, 4.5))
    axes = np.atleast_2d(axes)
    for ax, key, label in ((axes[0, 0], "rms_position_error", "RMS position error [m]"),
                           (axes[0, 1], "max_position_error", "max position error [m]")):
        x = np.asarray(o[key], float)[evaluated]
        x = x[np.isfinite(x)]
        if x.size:
            ax.hist(x, bins=60, color="tab:blue", alpha=0.85)
            for p, style in (("p50", "-"), ("p95", "--"), ("p99", ":")):
                ax.axvline(s[key][p], color="k", ls=style, lw=1.2, label=f"{p} {s[key][p]:.3f} m")
            ax.legend(loc="best")
        ax.set_xlabel(label)
        ax.set_ylabel("worlds")
        ax.grid(alpha=0.3)
    if "success_threshold_m" in s:
        axes[0, 0].axvline(s["success_threshold_m"], color="tab:red", lw=1.2,
                           label=f"success < {s['success_threshold_m']:g} m")
        axes[0, 0].legend(loc="best")
    axes[0, 0].set_title(
        f"{s['worlds']} worlds: success {100 * s['success_rate']:.1f} %, diverged {s['diverged']}, "
        f"hit ground {s['hit_ground']}, saturated {s['saturated']}, invalid {s['invalid']}", fontsize=9)
    if has_paths:
        idx = np.asarray(result.path_index)[:max_paths]
        P = np.asarray(result.positions)[:max_paths]
        ok = np.asarray(o["success"], bool)[idx] if "success" in o else np.ones(len(idx), bool)
        for k in np.argsort(~ok)[::-1]:  # failures drawn last, on top
            color, alpha = ("tab:blue", 0.25) if ok[k] else ("tab:red", 0.7)
            if not np.all(np.isfinite(P[k])):
                continue
            axes[1, 0].plot(P[k, :, 0], P[k, :, 1], lw=0.6, alpha=alpha, color=color)
            axes[1, 1].plot(result.time, P[k, :, 2], lw=0.6, alpha=alpha, color=color)
        if reference is not None:
            ref = np.asarray(reference)
            ref = ref[ref[:, 0] <= float(np.max(result.time)) + 1e-9]  # the flown part
            axes[1, 0].plot(ref[:, 1], ref[:, 2], "k--", lw=1.5, label="reference")
            axes[1, 1].plot(ref[:, 0], ref[:, 3], "k--", lw=1.5, label="reference")
            axes[1, 0].legend(loc="best")
        axes[1, 0].set_xlabel("x [m]")
        axes[1, 0].set_ylabel("y [m]")
        axes[1, 0].set_title(f"paths of {len(idx)} worlds (red: failed, {int((~ok).sum())})")
        axes[1, 0].axis("equal")
        axes[1, 1].set_xlabel("time [s]")
        axes[1, 1].set_ylabel("z [m]")
        axes[1, 1].set_title("altitude")
        for ax in axes[1]:
            ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path, dpi=100, overwrite=overwrite)
