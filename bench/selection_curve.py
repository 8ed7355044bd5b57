"""The goal selection's minFDE-MR trade-off, cross-validated (figures and a plot).

For every setting of the selection objective -- r from minFDE-optimal (0) to MR-optimal
(1), the disc radius ``goal_cover_m``, the refinement rounds, the heatmap temperature and
the lane midpoints (``goal_select_midpoints``) -- every scene of a cross-validation run is
forecast by the fold model that never trained on its place (out of fold), and scored
paired against the fold's MLP with lanes (``--baselines RUN``: another run's, cut into the
same folds):

    PYTHONPATH=. .venv/bin/python bench/selection_curve.py --cv runs/cv_goal \\
        --data ../shared/data/argoverse1/forecasting --map ../shared/data/argoverse1/hd_map \\
        --r 0,0.25,0.5,0.75,0.9,1 --cover 2.0 --refine 2 --temperature 1.25 --midpoints 0,1 \\
        --set goal_select_moves=64 --set goal_reach_m=30 --set goal_max_candidates=4 \\
        --png models/selection_curve.png

Selection is inference only: no retraining, 1-10 s per setting for 4,000 scenes here.
A run with no MLP with lanes (``eqdrive-train --no-baselines``, no ``--baselines``) is
scored paired against row 1 only -- the first value of every axis, so put the reference
setting first; its JSON then says ``"reference": "row 1"``, the MLP fields are null and
there is no plot (``--png`` is refused).
Any other inference key varies with ``--vary KEY=V1,V2`` (repeatable, YAML values); the
settings are the product of every axis. ``--folds 0,1,2`` scores only those folds' scenes
(choose on some folds, confirm on the others). Each row is also paired against the first
row (``Δ vs row 1``: the same scenes, so much tighter than against the MLP), and
``--bands`` adds the miss rate by speed band (eqdrive-eval's bands):

    PYTHONPATH=. .venv/bin/python bench/selection_curve.py --cv runs/cv_goal --data ... --map ... \\
        --r 0.25 --cover 2 --refine 2 --temperature 1.25 --midpoints 1 --set goal_select_moves=64 \\
        --vary goal_fast_cv_m=0,45 --vary goal_fast_temperature=0,1.5 --folds 0,1,2 --bands
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from eqdrive_ros.baselines.mlp import predict_mlp
from eqdrive_ros.evaluation.attribution import focal_speed, speed_band, speed_band_names
from eqdrive_ros.evaluation.evaluator import model_method, out_of_fold
from eqdrive_ros.evaluation.statistics import PairedDiff, mean_se, paired_difference
from eqdrive_ros.inference import scene_config_for
from eqdrive_ros.metrics import forecast_errors
from eqdrive_ros.overrides import parse_settings
from eqdrive_ros.training.cross_validation import load_fold_models, read_cv, scene_folds
from eqdrive_ros.training.samples import cached_samples


def floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v.strip()]


def parse_vary(item: str) -> tuple[str, list[object]]:
    """'goal_fast_cv_m=0,45' -> ('goal_fast_cv_m', [0, 45]) (YAML values)."""
    if "=" not in item:
        raise SystemExit(f"--vary expects KEY=V1,V2, got {item!r}")
    key, raw = item.split("=", 1)
    return key.strip(), [yaml.safe_load(v) for v in raw.split(",") if v.strip()]


def flags(text: str) -> list[bool]:
    """'0,1' -> [False, True]"""
    return [v.strip().lower() in ("1", "true", "on", "yes") for v in text.split(",") if v.strip()]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--cv", type=Path, required=True, help="cross-validation run (eqdrive-train --folds K --out RUN)")
    p.add_argument("--baselines", type=Path,
                   help="the MLP with lanes from this run instead (same folds; for a run trained with --no-baselines)")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--map", type=Path)
    p.add_argument("--r", type=floats, default=floats("0,0.25,0.5,0.615,0.75,0.9,1"), help="r values (comma list)")
    p.add_argument("--cover", type=floats, default=[2.0, 2.5], help="goal_cover_m values (comma list)")
    p.add_argument("--refine", type=ints, default=[1], help="goal_select_refine values (comma list)")
    p.add_argument("--temperature", type=floats, default=[1.0], help="goal_select_temperature values (comma list)")
    p.add_argument("--blur", type=floats, default=[0.0], help="goal_select_blur_m values (comma list; 0 = off)")
    p.add_argument("--midpoints", type=flags, default=[False],
                   help="goal_select_midpoints values (comma list of 0/1)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a fixed inference setting for every row (repeatable), e.g. goal_select_moves=32")
    p.add_argument("--vary", action="append", default=[], metavar="KEY=V1,V2",
                   help="another inference setting over these values (repeatable; YAML values)")
    p.add_argument("--folds", type=ints, help="score only the scenes of these folds (comma list; default: all)")
    p.add_argument("--bands", action="store_true", help="also the miss rate by speed band")
    p.add_argument("--json", type=Path, help="write the rows here")
    p.add_argument("--png", type=Path, help="plot minFDE against MR here")
    p.add_argument("--cache-dir", type=Path)
    args = p.parse_args(argv)

    vary = {key: values for key, values in (parse_vary(item) for item in args.vary)}
    folds = load_fold_models(args.cv, parse_settings(args.set), only=args.folds)
    first = next(m for m in folds.model if m is not None)
    samples = cached_samples([args.data], args.map, scene_config_for(first.model.cfg), args.cache_dir,
                             progress=False)
    rows = np.flatnonzero(samples.is_focal)
    fold_of_row = scene_folds(args.cv, samples)[samples.scene_of[rows]]
    if (fold_of_row < 0).any():
        print(f"{int((fold_of_row < 0).sum())} scenes lie outside the run's folds", file=sys.stderr)
        return 2
    if args.folds is not None:
        chosen = np.isin(fold_of_row, args.folds)
        rows, fold_of_row = rows[chosen], fold_of_row[chosen]
    batch = samples.subset(rows).batch
    band = speed_band(focal_speed(batch))  # [N]
    gt = batch.future[:, 0]
    mlp_lanes = folds.mlp_lanes
    if args.baselines is not None:
        if read_cv(args.baselines)["cells"] != read_cv(args.cv)["cells"]:
            print(f"{args.baselines} is cut into other folds than {args.cv}", file=sys.stderr)
            return 2
        mlp_lanes = load_fold_models(args.baselines, only=args.folds).mlp_lanes
    ref = None
    if any(m is None for m, f in zip(mlp_lanes, folds.model) if f is not None):
        where = f"{args.baselines} has" if args.baselines is not None else "the run has"
        if args.png:
            print(f"{where} no MLP with lanes in every fold, and --png plots against it: drop --png, or take "
                  "another run's with --baselines RUN", file=sys.stderr)
            return 2
        print(f"{where} no MLP with lanes in every fold (train them, or take another run's: --baselines RUN): "
              "every row is paired against row 1 only", file=sys.stderr)
    else:
        ref = forecast_errors(*out_of_fold(fold_of_row, [(lambda b, m=m: predict_mlp(m, b)) for m in mlp_lanes])(batch),
                              gt)
    print(f"{len(rows)} scenes, folds {sorted(set(fold_of_row.tolist()))} of {folds.folds}; MLP with lanes: "
          + (f"minFDE {mean_se(ref['minFDE']).fmt()}, MR {mean_se(ref['MR']).fmt()}" if ref is not None else "none"))
    names = speed_band_names()
    if args.bands:
        print("speed bands (m/s): " + ", ".join(f"{n} ({int((band == b).sum())})" for b, n in enumerate(names)))
    extra = list(vary)
    print("| midpoints | r | cover (m) | refine | T | blur (m) | " + "".join(f"{k} | " for k in extra)
          + "minFDE | MR | brier | Δ minFDE vs MLP+lanes | Δ MR vs MLP+lanes | Δ minFDE vs row 1 | Δ MR vs row 1 | "
          + ("MR by speed band | " if args.bands else "") + "s |")
    print("|---" * (14 + len(extra) + int(args.bands)) + "|")
    out = []
    first_err = None
    for mid, r, cover, refine, temp, blur, *values in itertools.product(
            args.midpoints, args.r, args.cover, args.refine, args.temperature, args.blur, *vary.values()):
        t0 = time.perf_counter()
        chosen_extra = dict(zip(extra, values))
        for f in folds.model:
            if f is not None:
                f.with_settings(goal_select_r=r, goal_cover_m=cover, goal_select_refine=refine,
                                goal_select_temperature=temp, goal_select_blur_m=blur, goal_select_midpoints=mid,
                                **chosen_extra)
        err = forecast_errors(*out_of_fold(fold_of_row, [model_method(f) if f is not None else None
                                                         for f in folds.model])(batch), gt)
        first_err = first_err if first_err is not None else err
        # against the MLP with lanes, when there is one
        d_fde, d_mr = ((paired_difference(err[k], ref[k]) if ref is not None else None) for k in ("minFDE", "MR"))
        s_fde, s_mr = (paired_difference(err[k], first_err[k]) for k in ("minFDE", "MR"))
        by_band = [float(err["MR"][band == b].mean()) if (band == b).any() else float("nan") for b in range(len(names))]
        row = {"midpoints": mid, "r": r, "cover_m": cover, "refine": refine, "temperature": temp, "blur_m": blur,
               **chosen_extra,
               "minFDE": mean_se(err["minFDE"]).mean, "minFDE_se": mean_se(err["minFDE"]).se,
               "MR": mean_se(err["MR"]).mean, "MR_se": mean_se(err["MR"]).se, "brier_minFDE": float(err["brier_minFDE"].mean()),
               "minFDE_rel": relative(d_fde)[0], "minFDE_rel_se": relative(d_fde)[1],
               "MR_rel": relative(d_mr)[0], "MR_rel_se": relative(d_mr)[1],
               "minFDE_vs_first": s_fde.relative, "minFDE_vs_first_se": s_fde.relative_se,
               "MR_vs_first": s_mr.relative, "MR_vs_first_se": s_mr.relative_se,
               "MR_by_band": dict(zip(names, by_band))}
        out.append(row)
        print(f"| {'on' if mid else 'off'} | {r:g} | {cover:g} | {refine} | {temp:g} | {blur:g} | "
              + "".join(f"{v} | " for v in values)
              + f"{mean_se(err['minFDE']).fmt()} | {mean_se(err['MR']).fmt()} | {row['brier_minFDE']:.3f} | "
              + (f"{d_fde.fmt()} | {d_mr.fmt()} | " if ref is not None else "– | – | ")
              + f"{s_fde.fmt()} | {s_mr.fmt()} | "
              + (" / ".join(f"{v:.3f}" for v in by_band) + " | " if args.bands else "")
              + f"{time.perf_counter() - t0:.0f} |", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"scenes": int(len(rows)), "folds": sorted(set(fold_of_row.tolist())), "mlp_lanes": {
            "minFDE": float(ref["minFDE"].mean()), "MR": float(ref["MR"].mean())} if ref is not None else None,
            "reference": "mlp_lanes" if ref is not None else "row 1", "rows": out}, indent=2) + "\n")
    if args.png and ref is not None:
        plot(out, float(ref["minFDE"].mean()), float(ref["MR"].mean()), args.png, len(rows), extra)
    return 0


def relative(d: PairedDiff | None) -> tuple[float | None, float | None]:
    """(relative difference, its SE) of a paired difference; (None, None) without one."""
    return (d.relative, d.relative_se) if d is not None else (None, None)


def ignored(key: str, settings: dict[str, object]) -> bool:
    """A fast agents' setting while goal_fast_cv_m is 0 (off): it changes nothing."""
    return key.startswith("goal_fast_") and key != "goal_fast_cv_m" and settings.get("goal_fast_cv_m", 1) == 0


def plot(rows: list[dict], ref_fde: float, ref_mr: float, png: Path, scenes: int, extra: list[str] = ()) -> None:
    """minFDE against MR, one line over r per combination of the other settings (``extra``:
    the --vary keys, named in the legend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        key = (row.get("midpoints", False), row["cover_m"], row["refine"], row["temperature"],
               tuple((k, row[k]) for k in extra))
        groups.setdefault(key, []).append(row)
    for (mid, cover, refine, temp, others), rs in groups.items():
        rs = sorted(rs, key=lambda x: x["r"])
        ax.errorbar([x["MR"] for x in rs], [x["minFDE"] for x in rs], xerr=[x["MR_se"] for x in rs],
                    yerr=[x["minFDE_se"] for x in rs], marker="o", capsize=2,
                    label=f"EqDrive, {'midpoints, ' if mid else ''}disc {cover:g} m, {refine} refine, T {temp:g}"
                    + "".join(f", {k} {v}" for k, v in others if not ignored(k, dict(others))))
        for x in rs:
            ax.annotate(f"r={x['r']:g}", (x["MR"], x["minFDE"]), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.plot([ref_mr], [ref_fde], "ks", label="MLP with lanes")
    ax.plot([ref_mr * 0.75], [ref_fde * 0.88], "r*", markersize=10, label="target (MR -25 %, minFDE -12 %)")
    ax.set_xlabel("miss rate (minFDE > 2 m)")
    ax.set_ylabel("minFDE (m)")
    ax.set_title(f"Goal selection objective r, out-of-fold over {scenes} scenes\n(bars: ± SE over scenes, unpaired; paired differences are in the table)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=120)


if __name__ == "__main__":
    sys.exit(main())
