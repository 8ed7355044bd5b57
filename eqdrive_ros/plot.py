"""``eqdrive-plot``: PNG of forecasts on real scenes, like the paper's figures.

Examples::

    eqdrive-plot --data ../shared/data/argoverse1/forecasting/1.csv.gz \\
                 --map ../shared/data/argoverse1/hd_map -o scene1.png
    eqdrive-plot --data ../shared/data/argoverse2/forecasting --limit 6 -o av2.png
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

from eqdrive_ros.core.scene_builder import SceneConfig
from eqdrive_ros.data.errors import DataError
from eqdrive_ros.errors import UsageError
from eqdrive_ros.evaluation.evaluator import default_methods
from eqdrive_ros.inference import Forecaster, scene_config_for
from eqdrive_ros.metrics import forecast_errors
from eqdrive_ros.model.checkpoint import CheckpointError
from eqdrive_ros.resources import default_model_path
from eqdrive_ros.training.samples import cached_samples
from eqdrive_ros.visualization.from_batch import figure_from_batch
from eqdrive_ros.visualization.scene_plot import save_figures

MAX_PANELS = 12


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="eqdrive-plot",
        description="Draw lanes, history, ground truth and the 6 predicted modes (shaded by probability).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("Examples::", 1)[1] if __doc__ else None,
    )
    p.add_argument("--data", type=Path, required=True, help="a scene file/folder or a directory of scenes")
    p.add_argument("--map", type=Path,
                   help="map folder: Argoverse 1 HD map (lane centerlines GeoJSON or vector-map XML) or the "
                   "road-level navmap (<CITY>.json), detected from the files (lanes for AV1 scenes)")
    p.add_argument("--model", type=Path, help="checkpoint (default: the shipped model)")
    p.add_argument("--method", default="model", choices=("model", "constant_velocity", "lane_following"))
    p.add_argument("--limit", type=int, default=6, help=f"scenes to draw (at most {MAX_PANELS})")
    p.add_argument("-o", "--output", type=Path, required=True, help="PNG file to write")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    try:
        if not 1 <= args.limit <= MAX_PANELS:
            raise UsageError(f"--limit must be between 1 and {MAX_PANELS}")
        forecaster = None
        if args.method == "model":
            forecaster = Forecaster.from_checkpoint(args.model or default_model_path())
        scene_cfg = scene_config_for(forecaster.model.cfg) if forecaster is not None else SceneConfig()
        samples = cached_samples([args.data], args.map, scene_cfg, None, limit=args.limit, workers=1,
                                 progress=False)
        agent = samples.subset(np.flatnonzero(samples.is_focal))
        traj, probs = default_methods(forecaster, scene_cfg.t_out)[args.method](agent.batch)
        errors = forecast_errors(traj, probs, agent.batch.future[:, 0])
        figures = []
        for i in range(len(agent)):
            sid = samples.scene_ids[agent.scene_of[i]]
            title = f"{sid} · {args.method} · minADE {errors['minADE'][i]:.2f} m, minFDE {errors['minFDE'][i]:.2f} m"
            figures.append(figure_from_batch(agent.batch, i, traj[i], probs[i], title))
        out = save_figures(figures, args.output)
        print(f"wrote {out} ({len(figures)} scenes)")
        return 0
    except (UsageError, DataError, CheckpointError) as exc:
        print(f"eqdrive-plot: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
