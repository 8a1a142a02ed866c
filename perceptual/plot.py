"""Figure 3 of the design paper: matched degradation level per test, +-2 standard errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def figure3(rows: list[dict], path: str | Path, title: str, series_key: str,
            series_labels: dict[str, str] | None = None) -> Path:
    """Plot ``rows`` (dicts with degradation, test, label, series_key, mean, se) as Figure 3.

    One panel per degradation, tests along x in the order first seen, one line per
    series (a measure, or the viewers), error bars +-2 standard errors.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    degs = list(dict.fromkeys(r["degradation"] for r in rows))
    tests = list(dict.fromkeys(r["test"] for r in rows))
    labels = {r["test"]: r["label"] for r in rows}
    series = list(dict.fromkeys(r[series_key] for r in rows))
    cols = 2 if len(degs) > 1 else 1
    nrows = int(np.ceil(len(degs) / cols))
    fig, axes = plt.subplots(nrows, cols, figsize=(6.2 * cols, 3.9 * nrows), squeeze=False,
                             sharey=True)
    x = np.arange(len(tests))
    offsets = np.linspace(-0.12, 0.12, len(series)) if len(series) > 1 else [0.0]
    for ax, deg in zip(axes.ravel(), degs):
        for off, name in zip(offsets, series):
            pts = {r["test"]: r for r in rows if r["degradation"] == deg and r[series_key] == name}
            colour = None
            # model sizes and codec rates are different axes: one line each, not joined
            for group in _groups([t for t in tests if t in pts]):
                xs = [tests.index(t) + off for t in group]
                line = ax.errorbar(xs, [pts[t]["mean"] for t in group],
                                   yerr=[2 * (pts[t]["se"] or 0.0) for t in group],
                                   marker="o", ms=4, capsize=3, lw=1.2, color=colour,
                                   label=None if colour else (series_labels or {}).get(name, name))
                colour = line[0].get_color()
            # tests farther than level 1 on some clips: the match is a floor, say how often
            for t in pts:
                if pts[t].get("beyond"):
                    ax.annotate(f"{pts[t]['beyond']}/{pts[t]['n']}>1", (tests.index(t) + off, 1.0),
                                fontsize=6, ha="center", va="bottom", color=colour,
                                xytext=(0, 2 + 7 * series.index(name)), textcoords="offset points")
        ax.set_title(deg.replace("_", " "))
        ax.set_xticks(x)
        ax.set_xticklabels([labels[t].replace(" (", "\n(") for t in tests], fontsize=8)
        ax.set_ylim(-0.03, 1.12)
        ax.grid(alpha=0.3)
        ax.set_ylabel("matched degradation level")
    for ax in axes.ravel()[len(degs):]:
        ax.set_visible(False)
    axes.ravel()[0].legend(fontsize=8, loc="upper right")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _groups(tests: list[str]) -> list[list[str]]:
    """Runs of neighbouring tests of one kind (``t...`` model sizes, ``kbps...`` codec rates)."""
    out: list[list[str]] = []
    for t in tests:
        kind = t.rstrip("0123456789.")
        if out and out[-1][0].rstrip("0123456789.") == kind:
            out[-1].append(t)
        else:
            out.append([t])
    return out


def mean_se(values) -> tuple[float, float | None]:
    """Mean and standard error (None for a single value)."""
    v = np.asarray(list(values), dtype=np.float64)
    if len(v) == 0:
        return float("nan"), None
    se = float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else None
    return float(v.mean()), se
