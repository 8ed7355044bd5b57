"""The goal selection's minFDE-MR trade-off, cross-validated (figures and a plot).

For every setting of the selection objective -- r from minFDE-optimal (0) to MR-optimal
(1), the disc radius ``goal_cover_m``, the refinement rounds, the heatmap temperature and
the lane midpoints (``goal_select_midpoints``) -- every scene of a cross-validation run is
forecast by the fold model that never trained on its place (out of fold), and scored
paired against the fold's MLP with lanes:

    PYTHONPATH=. .venv/bin/python bench/selection_curve.py --cv runs/cv_goal \\
        --data ../shared/data/argoverse1/forecasting --map ../shared/data/argoverse1/hd_map \\
        --r 0,0.25,0.5,0.75,0.9,1 --cover 2.0 --refine 2 --temperature 1.25 --midpoints 0,1 \\
        --set goal_select_moves=64 --set goal_reach_m=30 --set goal_max_candidates=4 \
        --png models/selection_curve.png

Selection is inference only: no retraining, ~10 s per setting for 4,000 scenes here.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

from eqdrive_ros.baselines.mlp import predict_mlp
from eqdrive_ros.evaluation.evaluator import model_method, out_of_fold
from eqdrive_ros.evaluation.statistics import mean_se, paired_difference
from eqdrive_ros.inference import scene_config_for
from eqdrive_ros.metrics import forecast_errors
from eqdrive_ros.overrides import parse_settings
from eqdrive_ros.training.cross_validation import load_fold_models, read_cv, scene_folds
from eqdrive_ros.training.samples import cached_samples


def floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v.strip()]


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
    p.add_argument("--json", type=Path, help="write the rows here")
    p.add_argument("--png", type=Path, help="plot minFDE against MR here")
    p.add_argument("--cache-dir", type=Path)
    args = p.parse_args(argv)

    folds = load_fold_models(args.cv, parse_settings(args.set))
    samples = cached_samples([args.data], args.map, scene_config_for(folds.model[0].model.cfg), args.cache_dir,
                             progress=False)
    rows = np.flatnonzero(samples.is_focal)
    fold_of_row = scene_folds(args.cv, samples)[samples.scene_of[rows]]
    if (fold_of_row < 0).any():
        print(f"{int((fold_of_row < 0).sum())} scenes lie outside the run's folds", file=sys.stderr)
        return 2
    batch = samples.subset(rows).batch
    gt = batch.future[:, 0]
    mlp_lanes = folds.mlp_lanes
    if args.baselines is not None:
        if read_cv(args.baselines)["cells"] != read_cv(args.cv)["cells"]:
            print(f"{args.baselines} is cut into other folds than {args.cv}", file=sys.stderr)
            return 2
        mlp_lanes = load_fold_models(args.baselines).mlp_lanes
    if any(m is None for m in mlp_lanes):
        print("no MLP with lanes in every fold (train them, or take another run's: --baselines RUN)", file=sys.stderr)
        return 2
    ref = forecast_errors(*out_of_fold(fold_of_row, [(lambda b, m=m: predict_mlp(m, b)) for m in mlp_lanes])(batch), gt)
    print(f"{len(rows)} scenes, {folds.folds} folds; MLP with lanes: minFDE {mean_se(ref['minFDE']).fmt()}, "
          f"MR {mean_se(ref['MR']).fmt()}")
    print("| midpoints | r | cover (m) | refine | T | blur (m) | minFDE | MR | brier | Δ minFDE vs MLP+lanes | Δ MR vs MLP+lanes | s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    out = []
    for mid, r, cover, refine, temp, blur in itertools.product(args.midpoints, args.r, args.cover, args.refine,
                                                               args.temperature, args.blur):
        t0 = time.perf_counter()
        for f in folds.model:
            f.with_settings(goal_select_r=r, goal_cover_m=cover, goal_select_refine=refine,
                            goal_select_temperature=temp, goal_select_blur_m=blur, goal_select_midpoints=mid)
        err = forecast_errors(*out_of_fold(fold_of_row, [model_method(f) for f in folds.model])(batch), gt)
        d_fde, d_mr = paired_difference(err["minFDE"], ref["minFDE"]), paired_difference(err["MR"], ref["MR"])
        row = {"midpoints": mid, "r": r, "cover_m": cover, "refine": refine, "temperature": temp, "blur_m": blur,
               "minFDE": mean_se(err["minFDE"]).mean, "minFDE_se": mean_se(err["minFDE"]).se,
               "MR": mean_se(err["MR"]).mean, "MR_se": mean_se(err["MR"]).se, "brier_minFDE": float(err["brier_minFDE"].mean()),
               "minFDE_rel": d_fde.relative, "minFDE_rel_se": d_fde.relative_se,
               "MR_rel": d_mr.relative, "MR_rel_se": d_mr.relative_se}
        out.append(row)
        print(f"| {'on' if mid else 'off'} | {r:g} | {cover:g} | {refine} | {temp:g} | {blur:g} | {mean_se(err['minFDE']).fmt()} | {mean_se(err['MR']).fmt()} | "
              f"{row['brier_minFDE']:.3f} | {d_fde.fmt()} | {d_mr.fmt()} | {time.perf_counter() - t0:.0f} |", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"scenes": int(len(rows)), "mlp_lanes": {
            "minFDE": float(ref["minFDE"].mean()), "MR": float(ref["MR"].mean())}, "rows": out}, indent=2) + "\n")
    if args.png:
        plot(out, float(ref["minFDE"].mean()), float(ref["MR"].mean()), args.png, len(rows))
    return 0


def plot(rows: list[dict], ref_fde: float, ref_mr: float, png: Path, scenes: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        groups.setdefault((row.get("midpoints", False), row["cover_m"], row["refine"], row["temperature"]), []).append(row)
    for (mid, cover, refine, temp), rs in groups.items():
        rs = sorted(rs, key=lambda x: x["r"])
        ax.errorbar([x["MR"] for x in rs], [x["minFDE"] for x in rs], xerr=[x["MR_se"] for x in rs],
                    yerr=[x["minFDE_se"] for x in rs], marker="o", capsize=2,
                    label=f"EqDrive, {'midpoints, ' if mid else ''}disc {cover:g} m, {refine} refine, T {temp:g}")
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
