"""``eqdrive-eval``: score a checkpoint and the baselines on a directory of scenes.

Examples::

    eqdrive-eval --data ../shared/data/argoverse1/forecasting --map ../shared/data/argoverse1/hd_map
    eqdrive-eval --data ../shared/data/argoverse2/forecasting --json out.json   # lanes from each scenario
    eqdrive-eval --data DIR --map MAP_DIR --split val --model runs/av1/best.pt --limit 500
    eqdrive-eval --data bags/argoverse_demo      # the scenes of a scene bag, with the lanes it carries

Prints a markdown table; ``--json OUT`` writes {"scenes": N, "model": {...},
"constant_velocity": {...}, "lane_following": {...}} (metres), and ``--csv OUT`` (default:
next to the JSON as <name>.scenes.csv) one row per scene.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np
import torch

from eqdrive_ros.core.scene_builder import SceneConfig
from eqdrive_ros.data.errors import DataError
from eqdrive_ros.errors import UsageError
from eqdrive_ros.training.device import DEVICE_HELP, resolve_device
from eqdrive_ros.evaluation.evaluator import default_methods, evaluate
from eqdrive_ros.ensemble import DEFAULT_RADIUS_M, SELECTIONS, EnsembleForecaster
from eqdrive_ros.inference import Forecaster, scene_config_for
from eqdrive_ros.model.checkpoint import CheckpointError
from eqdrive_ros.baselines.mlp import MlpModel, load_mlp
from eqdrive_ros.resources import default_mlp_lanes_path, default_mlp_path, default_model_path
from eqdrive_ros.training.samples import cached_samples
from eqdrive_ros.training.split import SPLITS
from eqdrive_ros.training.trainer import TrainConfig

LOG = logging.getLogger("eqdrive_ros.evaluate")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="eqdrive-eval",
        description="Score EqDrive and the constant-velocity / lane-following baselines "
        "(minADE, minFDE, MR, brier-minFDE at 3 s, K=6, AGENT only; plus 1 s / 2 s).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("Examples::", 1)[1] if __doc__ else None,
    )
    p.add_argument("--data", type=Path, required=True, help="directory of AV1 CSVs (.csv/.csv.gz) or AV2 scenario folders, or a scene bag "
                        "made by eqdrive-bag convert (its lanes; --map is then not needed)")
    p.add_argument("--map", type=Path,
                   help="map folder: Argoverse 1 HD map (lane centerlines GeoJSON or vector-map XML) or the "
                   "road-level navmap (<CITY>.json), detected from the files "
                   "(lanes for AV1 scenes; AV2 brings its own)")
    p.add_argument("--model", type=Path, action="append",
                   help="checkpoint (default: the shipped models/eqdrive_av1.pt); repeat it to score an "
                        "ensemble whose modes are chosen from the pooled modes of every member")
    p.add_argument("--ensemble-select", choices=SELECTIONS, default="merge",
                   help="how an ensemble's pooled modes are reduced to H (default merge: greedy by "
                        "probability, absorbing modes whose endpoints are within --ensemble-radius; "
                        "heatmap: goal-decoder members' proposal heatmaps averaged, modes chosen from them)")
    p.add_argument("--ensemble-radius", type=float, default=DEFAULT_RADIUS_M, metavar="M",
                   help=f"endpoint radius of the ensemble mode selection (default {DEFAULT_RADIUS_M} m)")
    p.add_argument("--no-model", action="store_true", help="score the baselines only")
    p.add_argument("--mlp", type=Path, help="MLP baseline checkpoint to score as a third baseline "
                   "(default: the shipped models/mlp_baseline_av1.pt when present)")
    p.add_argument("--mlp-lanes", type=Path, help="MLP-with-lanes baseline checkpoint, scored as 'mlp_lanes' "
                   "(default: the shipped models/mlp_lanes_av1.pt when present)")
    p.add_argument("--json", type=Path, help="write the summary as JSON here")
    p.add_argument("--csv", type=Path, help="write per-scene metrics here (default: <json>.scenes.csv)")
    p.add_argument("--limit", type=int, help="score only the first N scenes")
    p.add_argument("--split", choices=("all", "train", "val"), default="all",
                   help="score all scenes, or only those of the training run's train/val split")
    p.add_argument("--split-by", choices=SPLITS, default=TrainConfig.split,
                   help="how --split holds scenes out: 'place' (the trainer's default: the focal agent's "
                        "500 m grid cell) or 'scene' (by scene id)")
    p.add_argument("--val-fraction", type=float, default=TrainConfig.val_fraction,
                   help="validation share used by --split (default: the trainer's)")
    p.add_argument("--workers", type=int, help="processes that read the scenes (default: CPU count)")
    p.add_argument("--cache-dir", type=Path, help="reuse/build a feature cache here")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0 = all cores)")
    p.add_argument("--device", default="auto", help=f"where the model runs: {DEVICE_HELP}")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    try:
        return _run(args)
    except (UsageError, DataError, CheckpointError) as exc:
        print(f"eqdrive-eval: error: {exc}", file=sys.stderr)
        return 2


def _load_mlp_baseline(path: Path | None, default: Path, variant: str) -> MlpModel | None:
    """The MLP checkpoint of ``variant`` at ``path``, else the shipped one when present."""
    if path is None and not default.exists():
        return None
    path = path or default
    try:
        return load_mlp(path, variant)
    except (OSError, ValueError, RuntimeError) as exc:
        raise UsageError(f"cannot load the MLP baseline {path}: {exc}") from None


def _run(args: argparse.Namespace) -> int:
    if args.limit is not None and args.limit < 1:
        raise UsageError("--limit must be a positive number of scenes")
    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    forecaster = None
    scene_cfg = SceneConfig()
    if not args.no_model:
        paths = args.model or [default_model_path()]
        if len(paths) == 1:
            forecaster = Forecaster.from_checkpoint(paths[0])
        else:
            try:
                forecaster = EnsembleForecaster.from_checkpoints(paths, args.ensemble_radius, args.ensemble_select)
            except ValueError as exc:  # members that do not fit together
                raise UsageError(str(exc)) from None
        for member in getattr(forecaster, "members", [forecaster]):
            member.model.to(device)
        path = ", ".join(str(p) for p in paths)
        mc = forecaster.model.cfg
        scene_cfg = scene_config_for(mc)
        LOG.info("model %s on %s", path, device)
    mlp = _load_mlp_baseline(args.mlp, default_mlp_path(), "past")
    mlp_lanes = _load_mlp_baseline(args.mlp_lanes, default_mlp_lanes_path(), "lanes")
    from eqdrive_ros.bags.scenes import is_bag

    if args.map is None and not is_bag(args.data):
        LOG.warning("no --map: Argoverse 1 scenes are scored without lanes")
    t0 = time.perf_counter()
    samples = cached_samples([args.data], args.map, scene_cfg, args.cache_dir, limit=args.limit,
                             workers=args.workers, progress=not args.no_progress)
    rows = np.flatnonzero(samples.is_focal)
    if args.split != "all":
        is_val = samples.validation_scenes(args.split_by, args.val_fraction)
        keep = is_val[samples.scene_of[rows]]
        rows = rows[keep if args.split == "val" else ~keep]
    if len(rows) == 0:
        raise UsageError(f"no scenes left to score in {args.data} (split {args.split})")
    agent = samples.subset(rows)
    scene_index = agent.scene_of
    methods = default_methods(forecaster, scene_cfg.t_out, mlp, mlp_lanes)
    report = evaluate(agent.batch, [samples.scene_ids[i] for i in scene_index],
                      [samples.sources[i] for i in scene_index], methods)
    LOG.info("scored %d scenes in %.1f s (%d skipped)", len(rows), time.perf_counter() - t0, len(samples.skipped))
    print(report.markdown())
    if args.json:
        report.write_json(args.json)
    csv_path = args.csv or (args.json.with_suffix(".scenes.csv") if args.json else None)
    if csv_path:
        report.write_csv(csv_path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
