"""Plots of SPEC 6: alive / collided per step, update time per step and leader
distance per step (Gaussian filter, sigma = 20 steps, as in the paper)."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")  # files only: works on machines without a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.ndimage import gaussian_filter1d  # noqa: E402

SIGMA = 20.0


def smooth(y: np.ndarray, sigma: float = SIGMA) -> np.ndarray:
    """Gaussian filter that ignores NaN gaps (they stay NaN)."""
    y = np.asarray(y, dtype=np.float64)
    ok = np.isfinite(y)
    if not ok.any():
        return y
    num = gaussian_filter1d(np.where(ok, y, 0.0), sigma, mode="nearest")
    den = gaussian_filter1d(ok.astype(np.float64), sigma, mode="nearest")
    with np.errstate(invalid="ignore", divide="ignore"):
        out = num / den
    return np.where(ok, out, np.nan)


def _band(ax, x, per_env: np.ndarray, color: str, label: str):
    """Mean line with a +-1 std band over environments ([S, E] input)."""
    mean = np.nanmean(per_env, axis=1)
    ax.plot(x, mean, color=color, label=label)
    if per_env.shape[1] > 1:
        std = np.nanstd(per_env, axis=1)
        ax.fill_between(x, mean - std, mean + std, color=color, alpha=0.2, linewidth=0)


def _finish(fig, ax, title: str, ylabel: str, path: str):
    ax.set_title(title)
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_alive(steps, alive, collided, n_drones: int, path: str, title: str = ""):
    """Alive (blue) and collided so far (red); ``alive``/``collided`` [S, E]."""
    fig, ax = plt.subplots(figsize=(7, 4))
    _band(ax, steps, alive, "tab:blue", "alive")
    _band(ax, steps, collided, "tab:red", "collided")
    ax.set_ylim(0, n_drones + 1)
    _finish(fig, ax, title or "Drones alive / collided", f"drones (of {n_drones})", path)


def plot_update_time(steps, update_ms, path: str, title: str = ""):
    """Per-drone update time per step [S] in ms, raw and smoothed."""
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(steps, update_ms, color="tab:gray", alpha=0.35, linewidth=0.8, label="per step")
    ax.plot(steps, smooth(update_ms), color="tab:green", label=f"Gaussian filter (sigma={SIGMA:g})")
    _finish(fig, ax, title or "Update time per drone", "ms per drone update", path)


def plot_leader_distance(steps, distance, path: str, title: str = ""):
    """Mean leader distance of alive members per step ([S, E], NaN where none)."""
    fig, ax = plt.subplots(figsize=(7, 4))
    smoothed = np.stack([smooth(distance[:, e]) for e in range(distance.shape[1])], axis=1)
    _band(ax, steps, smoothed, "tab:purple", f"Gaussian filter (sigma={SIGMA:g})")
    _finish(fig, ax, title or "Mean distance to the leader", "units", path)


def plot_series(series: dict, out_dir: str, n_drones: int, label: str = "") -> list[str]:
    """The three SPEC 6 plots from a series dict (see ``cli.simulate``)."""
    steps = np.asarray(series["step"])
    per_env = series["per_env"]
    alive = np.asarray(per_env["alive"], dtype=np.float64).T
    collided = np.asarray(per_env["collided"], dtype=np.float64).T
    dist = np.asarray(per_env["leader_distance"], dtype=np.float64).T
    ms = np.asarray(series["update_ms"], dtype=np.float64)
    files = [os.path.join(out_dir, f) for f in ("alive.png", "update_time.png", "leader_distance.png")]
    prefix = f"{label}: " if label else ""
    plot_alive(steps, alive, collided, n_drones, files[0], prefix + "drones alive / collided")
    plot_update_time(steps, ms, files[1], prefix + "update time per drone")
    plot_leader_distance(steps, dist, files[2], prefix + "mean distance to the leader")
    return files


def plot_position_error(error: np.ndarray, tolerance: float, path: str, title: str = ""):
    """Largest JAX-PyBullet position difference per step (log scale)."""
    fig, ax = plt.subplots(figsize=(7, 4))
    steps = np.arange(1, len(error) + 1)
    ax.semilogy(steps, np.maximum(error, 1e-17), color="tab:blue", label="max |p_jax - p_pybullet|")
    ax.axhline(tolerance, color="tab:red", linestyle="--", label=f"tolerance {tolerance:g}")
    _finish(fig, ax, title or "JAX vs PyBullet position error", "units", path)


def plot_learning_curve(drone_steps, mean_reward, alive_fraction, path: str, title: str = ""):
    """Mean reward per member step, and the alive fraction, against drone-steps."""
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(drone_steps, mean_reward, color="tab:blue", alpha=0.35, linewidth=0.8)
    if len(mean_reward) > 5:
        ax.plot(
            drone_steps,
            smooth(mean_reward, max(2.0, len(mean_reward) / 20)),
            color="tab:blue",
            label="mean reward per member step",
        )
    else:
        ax.lines[-1].set_label("mean reward per member step")
    twin = ax.twinx()
    twin.plot(drone_steps, alive_fraction, color="tab:red", alpha=0.7, label="alive fraction")
    twin.set_ylim(0, 1.05)
    twin.set_ylabel("alive fraction of members", color="tab:red")
    ax.set_xlabel("drone-steps")
    handles = ax.get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0]
    ax.legend(handles=handles, loc="lower right")
    ax.set_title(title or "Learning curve")
    ax.set_ylabel("mean reward")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _mean_band(per_scene: np.ndarray, level: float = 0.95):
    """Mean over scenes and its Student t half-width per step ([S, E] in, NaN ignored)."""
    from scipy import stats

    ok = np.isfinite(per_scene)
    n = ok.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.nanmean(np.where(ok, per_scene, np.nan), axis=1)
        sd = np.nanstd(np.where(ok, per_scene, np.nan), axis=1, ddof=1)
        half = stats.t.ppf(0.5 + level / 2, np.maximum(n - 1, 1)) * sd / np.sqrt(np.maximum(n, 1))
    return mean, np.where(n > 1, half, np.nan)


def plot_band_lines(series: dict, path: str, title: str, ylabel: str, ylim=None):
    """One line per entry of ``series`` (name -> [S, E] per-step values), the
    mean over E with its 95 % band."""
    import warnings

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for k, (name, values) in enumerate(series.items()):
        values = np.asarray(values, dtype=np.float64)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # steps with no value in any scene
            mean, half = _mean_band(values)
        x = np.arange(1, len(mean) + 1)
        color = f"C{k % 10}"
        ax.plot(x, mean, color=color, label=name, linewidth=1.2)
        ax.fill_between(x, mean - half, mean + half, color=color, alpha=0.2, linewidth=0)
    if ylim is not None:
        ax.set_ylim(*ylim)
    _finish(fig, ax, title, ylabel, path)


def plot_per_scene(values: dict, reference: dict, path: str, title: str, ylabel: str):
    """Box plot with every scene as a dot (jittered), one column per policy;
    the reference scene's value as a red diamond."""
    fig, ax = plt.subplots(figsize=(max(5, 1.6 * len(values) + 2), 4.5))
    names = list(values)
    data = [np.asarray(values[n], dtype=np.float64) for n in names]
    ax.boxplot(data, widths=0.5, showfliers=False)
    jitter = np.random.default_rng(0)  # fixed: the same figure every time
    for k, d in enumerate(data, start=1):
        ax.scatter(k + jitter.uniform(-0.15, 0.15, d.size), d, s=14, color="tab:blue", alpha=0.7, zorder=3)
        if reference.get(names[k - 1]) is not None:
            ax.scatter(
                [k],
                [reference[names[k - 1]]],
                marker="D",
                s=40,
                color="tab:red",
                zorder=4,
                label="reference layout" if k == 1 else None,
            )
    ax.set_xticks(range(1, len(names) + 1), names, rotation=20 if len(names) > 4 else 0)
    ax.set_title(title)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3, axis="y")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_seed_curves(drone_steps, reward, alive, path: str, title: str = ""):
    """Learning curves of S seeds trained side by side: the mean over seeds
    with the band between the lowest and highest seed, for the mean reward
    and the alive fraction ([I, S] arrays)."""
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for ax, values, name, color in (
        (a, reward, "mean reward per member step", "tab:blue"),
        (b, alive, "alive fraction of members", "tab:red"),
    ):
        values = np.asarray(values, dtype=np.float64)
        sigma = max(1.0, len(values) / 40)
        smoothed = np.stack([smooth(values[:, k], sigma) for k in range(values.shape[1])], axis=1)
        for k in range(values.shape[1]):
            ax.plot(drone_steps, smoothed[:, k], color=color, alpha=0.25, linewidth=0.7)
        ax.plot(drone_steps, smoothed.mean(axis=1), color=color, label=f"mean of {values.shape[1]} seeds")
        ax.fill_between(
            drone_steps,
            smoothed.min(axis=1),
            smoothed.max(axis=1),
            color=color,
            alpha=0.15,
            linewidth=0,
            label="lowest to highest seed",
        )
        ax.set_xlabel("drone-steps per seed")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right")
    fig.suptitle(title or "Learning curves")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_paper_panels(series: dict, n_drones: int, path: str, title: str = ""):
    """The paper's Figures 4-7 side by side: one row per policy (name ->
    series dict of one reference run, see ``evaluation.series_dict``), panels
    alive / collided, update time per drone (smoothed) and leader distance."""
    names = list(series)
    fig, axes = plt.subplots(len(names), 3, figsize=(15, 2.6 * len(names)), squeeze=False)
    for row, name in enumerate(names):
        s = series[name]
        steps = np.asarray(s["step"])
        alive = np.asarray(s["per_env"]["alive"][0], dtype=np.float64)
        collided = np.asarray(s["per_env"]["collided"][0], dtype=np.float64)
        ms = np.asarray([np.nan if v is None else v for v in s["update_ms"]], dtype=np.float64)
        dist = np.asarray([np.nan if v is None else v for v in s["per_env"]["leader_distance"][0]], dtype=np.float64)
        ax = axes[row, 0]
        ax.plot(steps, alive, color="tab:blue", label="alive")
        ax.plot(steps, collided, color="tab:red", label="collided")
        ax.set_ylim(0, n_drones + 1)
        ax.set_ylabel(f"{name}\ndrones")
        ax.legend(loc="center right", fontsize=8)
        axes[row, 1].plot(steps, smooth(ms * 1e3), color="tab:green")
        axes[row, 1].set_ylabel("us per drone update")
        axes[row, 2].plot(steps, smooth(dist), color="tab:purple")
        axes[row, 2].set_ylabel("leader distance")
        for ax in axes[row]:
            ax.grid(alpha=0.3)
    for ax, head in zip(
        axes[0],
        (
            "alive / collided",
            f"update time (Gaussian sigma={SIGMA:g})",
            f"mean leader distance (Gaussian sigma={SIGMA:g})",
        ),
    ):
        ax.set_title(head)
    for ax in axes[-1]:
        ax.set_xlabel("step")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_obstacle_sweep(counts, summaries: dict, path: str, title: str, ylabel: str, ylim=None):
    """Mean with its 95 % interval against obstacle count; ``summaries`` maps
    a name to a list (one per count) of ``{"mean", "ci_low", "ci_high"}``."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for k, (name, rows) in enumerate(summaries.items()):
        mean = np.array([np.nan if r["mean"] is None else r["mean"] for r in rows], dtype=np.float64)
        lo = np.array([np.nan if r["ci_low"] is None else r["ci_low"] for r in rows], dtype=np.float64)
        hi = np.array([np.nan if r["ci_high"] is None else r["ci_high"] for r in rows], dtype=np.float64)
        color = f"C{k % 10}"
        ax.plot(counts, mean, marker="o", color=color, label=name)
        ax.fill_between(counts, lo, hi, color=color, alpha=0.15, linewidth=0)
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.set_xlabel("obstacles")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_training_grid(curves: dict, path: str, title: str = ""):
    """Learning curves of many runs: ``curves`` maps a panel title to
    {label: (drone_steps, mean_reward, alive_fraction)}; rewards solid,
    alive fraction dashed on a second axis."""
    names = list(curves)
    cols = min(3, len(names))
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.2 * rows), squeeze=False)
    for ax, name in zip(axes.flat, names):
        twin = ax.twinx()
        for k, (label, (x, reward, alive)) in enumerate(curves[name].items()):
            color = f"C{k % 10}"
            ax.plot(
                x, smooth(reward, max(2.0, len(reward) / 20)) if len(reward) > 5 else reward, color=color, label=label
            )
            twin.plot(x, alive, color=color, linestyle="--", alpha=0.6)
        twin.set_ylim(0, 1.05)
        twin.set_ylabel("alive fraction (dashed)")
        ax.set_title(name)
        ax.set_xlabel("drone-steps")
        ax.set_ylabel("mean reward (solid)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    for ax in list(axes.flat)[len(names) :]:
        ax.set_visible(False)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
