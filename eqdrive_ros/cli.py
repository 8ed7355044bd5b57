"""``eqdrive``: the package's umbrella command.

Each tool of the package also has its own executable (``predictor``, ``eqdrive-train``,
...); ``eqdrive`` reports the version and where the install's files are.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from eqdrive_ros import __version__
from eqdrive_ros.resources import (
    default_model_path,
    default_params_path,
    default_short_history_model_path,
    share_dir,
)


def _info(_: argparse.Namespace) -> int:
    """Print version and resolved install paths (what ``ros2 run`` would use)."""
    model = default_model_path()
    params = default_params_path()
    print(f"eqdrive_ros {__version__}")
    print(f"share dir:       {share_dir()}")
    short = default_short_history_model_path()
    print(f"default model:   {model}{'' if model.exists() else '  (missing)'}")
    print(f"short history:   {short}{'' if short.exists() else '  (missing)'}")
    print(f"default params:  {params}{'' if params.exists() else '  (missing)'}")
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_prefix

        print(f"ament prefix:    {get_package_prefix('eqdrive_ros')}")
    except ImportError:
        print("ament prefix:    ament_index_python not installed")
    except PackageNotFoundError:
        print("ament prefix:    not in the ament index (run `make install`)")
    except OSError:
        print("ament prefix:    AMENT_PREFIX_PATH is not set (source your workspace or export it)")
    return 0


def _synth(args: argparse.Namespace) -> int:
    """Write generated Argoverse-format scenes and their navmap (no real data involved)."""
    from eqdrive_ros.data.synthetic import write_dataset

    if args.scenes < 1:
        print("eqdrive synth: error: --scenes must be >= 1", file=sys.stderr)
        return 2
    paths = write_dataset(args.out, args.scenes, seed=args.seed, compress=args.gzip)
    print(f"wrote {len(paths)} scenes to {args.out / 'scenes'} and the junction map to {args.out / 'hd_map'} (lane centerlines) and {args.out / 'navmap'} (road graph)")
    return 0


def _curve(args: argparse.Namespace) -> int:
    """Draw a training run's curves (its log.csv) as a PNG."""
    from eqdrive_ros.visualization.training_curve import plot_training_log

    log = args.run / "log.csv" if args.run.is_dir() else args.run
    if not log.is_file():
        print(f"eqdrive curve: error: {log}: no training log (pass a run directory of eqdrive-train)", file=sys.stderr)
        return 2
    try:
        out = plot_training_log(log, args.output, title=args.title or "")
    except ValueError as exc:
        print(f"eqdrive curve: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


def _configure(args: argparse.Namespace) -> int:
    """Write a checkpoint with other inference settings (the goal selection's objective,
    pools, candidate cap): the node and every tool then use them. Weights unchanged."""
    from eqdrive_ros.overrides import parse_settings
    from eqdrive_ros.errors import UsageError
    from eqdrive_ros.inference import apply_inference_settings
    from eqdrive_ros.model.checkpoint import CheckpointError, load_checkpoint, save_checkpoint

    try:
        settings = parse_settings(args.set)
        if not settings:
            raise UsageError("nothing to change: pass --set KEY=VALUE")
        model, extra = load_checkpoint(args.model)
        before = {k: getattr(model.cfg, k) for k in settings if hasattr(model.cfg, k)}
        apply_inference_settings(model, settings)
    except (UsageError, CheckpointError, ValueError) as exc:
        print(f"eqdrive configure: error: {exc}", file=sys.stderr)
        return 2
    history = list(extra.get("inference_settings_history", []))
    history.append({"from": before, "to": settings})
    save_checkpoint(args.output or args.model, model, {**extra, "inference_settings_history": history})
    print(f"wrote {args.output or args.model}: " + ", ".join(f"{k} {before.get(k)!r} -> {v!r}" for k, v in settings.items()))
    return 0


def _compare(args: argparse.Namespace) -> int:
    """Paired comparison of two per-scene files (evaluation/compare.py)."""
    from eqdrive_ros.errors import UsageError
    from eqdrive_ros.evaluation.compare import DEFAULT_METRICS, compare, markdown, parse_sides

    try:
        a, b = parse_sides(args.a), parse_sides(args.b)
        rows, scenes = compare(a, b, args.metric or DEFAULT_METRICS,
                               intersect=args.intersect)
    except (UsageError, ValueError) as exc:
        print(f"eqdrive compare: error: {exc}", file=sys.stderr)
        return 2
    print(markdown(a, b, rows, scenes))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="eqdrive",
        description=(
            "EqDrive motion forecasting for ROS 2. The node runs as "
            "`ros2 run eqdrive_ros predictor`; this command reports on the install."
        ),
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    info = sub.add_parser("info", help="print version and resolved install paths")
    info.set_defaults(func=_info)
    synth = sub.add_parser(
        "synth",
        help="generate Argoverse-format scenes at a synthetic junction (for demos and tests)",
        description="Write N scenes in the Argoverse 1 forecasting CSV format plus the lane map "
        "of the junction they drive through (hd_map/ GeoJSON and navmap/ JSON). Usable wherever real AV1 data is: "
        "eqdrive-eval --data OUT/scenes --map OUT/hd_map.",
    )
    synth.add_argument("out", type=Path, help="output folder (gets scenes/, hd_map/ and navmap/)")
    synth.add_argument("--scenes", type=int, default=12, help="number of scenes (default 12)")
    synth.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    synth.add_argument("--gzip", action="store_true", help="write .csv.gz instead of .csv")
    synth.set_defaults(func=_synth)
    curve = sub.add_parser("curve", help="draw a training run's loss / val minFDE / MR curves as a PNG",
                           description="Plot the log.csv of an eqdrive-train run: training loss, validation "
                           "minFDE and miss rate per epoch, the best epoch marked.")
    curve.add_argument("run", type=Path, help="run directory (holding log.csv) or a log.csv")
    curve.add_argument("-o", "--output", type=Path, default=Path("training.png"), help="PNG to write")
    curve.add_argument("--title", help="figure title")
    curve.set_defaults(func=_curve)
    conf = sub.add_parser("configure", help="write inference settings (e.g. goal_select_r) into a checkpoint",
                          description="Change inference-only settings of a checkpoint -- the goal selection's "
                          "objective goal_select_r (0 minFDE-optimal .. 1 MR-optimal), its pools and the proposals' "
                          "reach (goal_cover_m, goal_select_refine, goal_select_temperature, goal_select_pool, "
                          "goal_select_moves, goal_select_blur_m, goal_select_midpoints, goal_select_centroid, "
                          "goal_max_candidates, goal_reach_m, goal_reach_speed_factor; goal_fast_cv_m with goal_fast_midpoints, goal_fast_cover_m and "
                          "goal_fast_temperature for the agents faster than that) -- and write it (the weights "
                          "are unchanged; the "
                          "change is recorded in the checkpoint). The node and every tool then use them; "
                          "eqdrive-eval --set tries settings without writing.")
    conf.add_argument("model", type=Path, help="checkpoint (.pt)")
    conf.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="setting (repeatable)")
    conf.add_argument("-o", "--output", type=Path, help="write here instead of over MODEL")
    conf.set_defaults(func=_configure)
    comp = sub.add_parser("compare", help="paired comparison of two per-scene result files of eqdrive-eval",
                          description="Compare method A of one per-scene CSV (eqdrive-eval --json OUT writes "
                          "OUT.scenes.csv) with method B of another (or the same) on the same scenes: means "
                          "± standard errors and the paired difference A - B with its SE, absolute and relative. "
                          "A side is FILE[#METHOD] (default method: model), e.g. runs/new/eval.scenes.csv "
                          "models/cv/shipped_recipe.scenes.csv.gz#mlp_lanes; several joined by '+' are their "
                          "per-scene mean, e.g. the two stored runs of the shipped recipe: "
                          "models/cv/shipped_recipe.scenes.csv.gz+models/cv/shipped_recipe_rerun.scenes.csv.gz "
                          "(two trainings differ by their training noise; their mean has less of it).")
    comp.add_argument("a", metavar="A", help="FILE[#METHOD][+FILE[#METHOD]...]")
    comp.add_argument("b", metavar="B", help="FILE[#METHOD][+FILE[#METHOD]...]: the reference")
    comp.add_argument("--metric", action="append", metavar="NAME",
                      help="metric to compare (repeatable; default minADE, minFDE, MR, brier_minFDE)")
    comp.add_argument("--intersect", action="store_true",
                      help="compare on the scenes both files hold (default: they must hold the same scenes)")
    comp.set_defaults(func=_compare)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args))
    except BrokenPipeError:  # `eqdrive compare ... | head`: the reader left; not an error of ours
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # Python's flush at exit must not raise again
        return 0


if __name__ == "__main__":
    sys.exit(main())
