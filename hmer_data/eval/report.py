"""Table II as markdown and the placement-error CDF as a PNG."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hmer_data.eval.methods import PAPER_TABLE_II, label  # noqa: E402


def _pct(v: float | None, ci: list | None = None) -> str:
    if v is None:
        return "N/A"
    s = f"{100 * v:.1f}%"
    if ci and ci[0] is not None:
        s += f" [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"
    return s


def _num(v: float | None, unit: str, ci: list | None = None) -> str:
    if v is None:
        return "N/A"
    s = f"{v:.1f} {unit}"
    if ci and ci[0] is not None:
        s += f" [{ci[0]:.1f}, {ci[1]:.1f}]"
    return s


def table_markdown(metrics: dict[str, dict[str, Any]], paired: list[dict[str, Any]] | None = None) -> str:
    """Table II: ours with 95% CIs, and the paper's figure for the same method beside it."""
    lines = [
        "| Method | Task Success Rate (↑) | Avg. Cycle Time (↓) | Mean Placement Error (↓) | Releases < 2 cm | Collision Rate (↓) | Episodes |",
        "|---|---|---|---|---|---|---|",
    ]
    for method, m in metrics.items():
        lines.append(
            f"| {label(method)} | {_pct(m['success_rate'], m['success_rate_ci95'])} | "
            f"{_num(m['mean_cycle_time_s'], 's', m['mean_cycle_time_s_ci95'])} | "
            f"{_num(m['mean_placement_error_cm'], 'cm', m['mean_placement_error_cm_ci95'])} | "
            f"{_pct(m['share_releases_under_2cm'])} | {_pct(m['collision_rate'], m['collision_rate_ci95'])} | {m['episodes']} |"
        )
        if method in PAPER_TABLE_II:
            name, sr, ct, pe, cr = PAPER_TABLE_II[method]
            fmt = lambda v, u: "N/A" if v is None else f"{v} {u}".strip()  # noqa: E731
            lines.append(f"| *paper: {name}* | *{fmt(sr, '%')}* | *{fmt(ct, 's')}* | *{fmt(pe, 'cm')}* | | *{fmt(cr, '%')}* | *500* |")
    out = (
        "\n".join(lines)
        + "\n\nBrackets: 95% confidence intervals (Wilson for rates, normal for means). Cycle time over successes; placement error over every set-down in the slot.\n"
    )
    failures = [
        f"- {label(method)}: " + ", ".join(f"{k} {v}" for k, v in m["failures_by_reason_and_phase"].items())
        for method, m in metrics.items()
        if m.get("failures_by_reason_and_phase")
    ]
    if failures:
        out += "\nFailures by reason @ the planner's phase:\n\n" + "\n".join(failures) + "\n"
    started = [
        f"- {label(method)}: " + ", ".join(f"{k} {v}" for k, v in m["failures_by_first_retry"].items())
        for method, m in metrics.items()
        if m.get("failures_by_first_retry")
    ]
    if started:
        out += (
            "\nFailures by what started them, the planner's first recovery (`none:reason@phase` where it never recovered):\n\n"
            + "\n".join(started)
            + "\n"
        )
    for p in paired or []:
        out += (
            f"\nPaired on {p['scenarios']} scenarios, {label(p['first'])} vs {label(p['second'])}: both succeed {p['both_succeed']}, "
            f"only the first {p['only_first']}, only the second {p['only_second']}, neither {p['neither']}; "
            f"exact McNemar p = {p['mcnemar_p']:.3g}.\n"
        )
    return out


def placement_cdf(errors_cm: dict[str, list[float]], path: Path) -> None:
    """Cumulative distribution of the placement error of every release, one curve per method."""
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for method, errs in errors_cm.items():
        if not errs:
            continue
        x = np.sort(np.asarray(errs))
        ax.step(x, np.arange(1, len(x) + 1) / len(x), where="post", label=f"{label(method)} (n={len(x)})")
    ax.axvline(2.0, color="grey", ls="--", lw=0.8)
    ax.text(2.05, 0.03, "2 cm", color="grey")
    if not any(errors_cm.values()):
        ax.text(0.5, 0.5, "no set-down in the slot", ha="center", transform=ax.transAxes)
    _save_cdf(fig, ax, path, "placement error at release [cm]", "fraction of releases", "Placement accuracy (CDF)", "lower right")


def cycle_time_cdf(cycle_times_s: dict[str, list[float]], path: Path) -> None:
    """Cumulative distribution of the cycle time of every successful episode, one curve per method.

    A curve ends at its method's success rate (the failures never finish), so the figure shows how
    fast and how often at once.
    """
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for method, times in cycle_times_s.items():
        done = np.sort(np.asarray([t for t in times if np.isfinite(t)]))
        if not len(times):
            continue
        ax.step(
            np.concatenate([[0.0], done]),
            np.arange(len(done) + 1) / len(times),
            where="post",
            label=f"{label(method)} ({len(done)}/{len(times)})",
        )
    _save_cdf(fig, ax, path, "cycle time [s]", "fraction of episodes finished", "Cycle time (CDF over all episodes)", "upper left")


def _save_cdf(fig, ax, path: Path, xlabel: str, ylabel: str, title: str, legend_loc: str) -> None:
    """The axes and labels the CDF figures share, then the file."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_ylim(0, 1.02)
    ax.set_xlim(left=0)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc=legend_loc, fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
