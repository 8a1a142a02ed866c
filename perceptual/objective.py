"""The objective observer: Figure 3 without a room of viewers.

For each held-out clip, each test movie and each degradation, the observer finds
the level at which the degraded original is as far from the original as the test
movie is, by each measure of ``measures`` (PSNR, SSIM, mouth-weighted PSNR). Every
degradation's distance grows with its level (``tests/test_degradations.py``), so the
level is found on a ladder of levels by linear interpolation. A test movie farther
from the original than the degradation's level 1 is reported at 1 and counted in
``beyond`` (the degradation cannot be made as bad as that test).

Matched levels are averaged over clips; the error bars are +-2 standard errors
over clips, as the paper's are over viewers.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from facecast.model.combined import Model
from facecast.corpus.reader import Corpus
from facecast.perceptual.measures import LABELS, MEASURES, as_score, distances
from facecast.perceptual.movies import (PAPER_TESTS, PerceptualError, degraded, held_out_clips,
                                        load_view, make_test_movie, parse_tests, project_view)
from facecast.perceptual.plot import figure3, mean_se
from facecast.progress import track


def match_level(levels: np.ndarray, ladder: np.ndarray, target: float) -> tuple[float, bool]:
    """(level, beyond): where the increasing ``ladder`` of distances reaches ``target``."""
    ladder = np.maximum.accumulate(np.asarray(ladder, dtype=np.float64))
    if target >= ladder[-1]:
        return float(levels[-1]), True
    if target <= ladder[0]:
        return float(levels[0]), False
    i = int(np.searchsorted(ladder, target, side="left"))
    lo, hi = ladder[i - 1], ladder[i]
    frac = 0.0 if hi <= lo else (target - lo) / (hi - lo)
    return float(levels[i - 1] + frac * (levels[i] - levels[i - 1])), False


def default_tests(model: Model, kbps=(1.0, 4.0)) -> list[str]:
    tests = [t for t in PAPER_TESTS if int(t[1:]) <= model.t_combined]
    return tests + [f"kbps{r:g}" for r in kbps]


def run_objective(model: Model, corpus: Corpus, out_dir: str | Path, tests=None,
                  degradations=None, n_clips: int = 20, n_levels: int = 41,
                  max_frames: int | None = None, progress: bool = True) -> dict:
    """Match every test movie on ``n_clips`` held-out clips; write CSVs, a PNG and a JSON summary."""
    from facecast.plugins.degradations import PAPER_ORDER, degradations as registry

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    specs = parse_tests(tests or default_tests(model), model)
    names = list(degradations or [n for n in PAPER_ORDER] +
                 [n for n in registry.names() if n not in PAPER_ORDER])
    for name in names:
        registry.get(name)                      # an unknown name fails before any work
    if n_levels < 3:
        raise PerceptualError(f"levels: need at least 3, got {n_levels}")
    levels = np.linspace(0.0, 1.0, n_levels)
    clips = held_out_clips(model, corpus, n_clips)
    per_clip, ladder_rows, movie_rows = [], [], []
    worst_drop = {n: 0.0 for n in names}
    for clip in track(clips, "objective observer", enabled=progress):
        view = load_view(clip, max_frames=max_frames)
        original = view.original
        params = project_view(model, view)
        test_d = {}
        for spec in specs:
            movie, info = make_test_movie(model, view, spec, params)
            test_d[spec.key] = distances(original, movie, view.masks)
            movie_rows.append({"clip": clip.name, "test": spec.key, **info,
                               **{m: as_score(m, test_d[spec.key][m]) for m in MEASURES}})
        for name in names:
            ladder = [distances(original, degraded(view, name, lv), view.masks) for lv in levels]
            for lv, d in zip(levels, ladder):
                ladder_rows.append({"clip": clip.name, "degradation": name, "level": float(lv),
                                    **{m: d[m] for m in MEASURES}})
            for m in MEASURES:
                arr = np.array([d[m] for d in ladder])
                # how far the ladder ever steps back (0 for a monotone ladder), relative
                drop = float(np.max(np.maximum.accumulate(arr) - arr) / max(arr.max(), 1e-12))
                worst_drop[name] = max(worst_drop[name], drop)
                for spec in specs:
                    level, beyond = match_level(levels, arr, test_d[spec.key][m])
                    per_clip.append({"clip": clip.name, "test": spec.key, "degradation": name,
                                     "measure": m, "level": level, "beyond": beyond})
    summary = []
    for name in names:
        for m in MEASURES:
            for spec in specs:
                rows = [r for r in per_clip if r["degradation"] == name and r["measure"] == m
                        and r["test"] == spec.key]
                mean, se = mean_se(r["level"] for r in rows)
                summary.append({"degradation": name, "measure": m, "test": spec.key,
                                "label": spec.label(model), "mean": mean, "se": se,
                                "n": len(rows), "beyond": sum(r["beyond"] for r in rows)})
    _write_csv(out / "objective.csv", summary)
    _write_csv(out / "objective_clips.csv", per_clip)
    _write_csv(out / "objective_movies.csv", movie_rows)
    _write_csv(out / "objective_ladder.csv", ladder_rows)
    png = plot_objective(summary, out / "objective.png", len(clips))
    result = {"clips": [c.name for c in clips], "tests": [s.key for s in specs],
              "degradations": names, "levels": n_levels, "model_id": model.model_id,
              "t_combined": model.t_combined, "csv": str(out / "objective.csv"), "png": str(png),
              "ladder_worst_step_back": worst_drop,
              "movies": {s.key: {m: float(np.mean([r[m] for r in movie_rows if r["test"] == s.key]))
                                 for m in MEASURES} for s in specs}}
    (out / "objective.json").write_text(json.dumps(result, indent=1))
    return result


def plot_objective(summary: list[dict], path: Path, n_clips: int) -> Path:
    return figure3(summary, path, f"Objective observer: level at which the degraded original is as "
                   f"far from it as the test movie ({n_clips} held-out clips, +-2 SE)", "measure", LABELS)


def replot(out_dir: str | Path) -> Path:
    """Redraw objective.png from the objective.csv of an earlier run."""
    out = Path(out_dir)
    with open(out / "objective.csv") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        r["mean"] = float(r["mean"])
        r["se"] = float(r["se"]) if r["se"] else None
        r["n"], r["beyond"] = int(r["n"]), int(r["beyond"])
    return plot_objective(rows, out / "objective.png", max(r["n"] for r in rows))


def _write_csv(path: Path, rows: list[dict]) -> None:
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)
