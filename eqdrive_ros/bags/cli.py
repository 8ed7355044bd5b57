"""``eqdrive-bag``: Argoverse scenes as rosbag2 MCAP bags, replayed through the predictor.

A thin layer over the library functions of :mod:`eqdrive_ros.bags` (and the DDS player
in :mod:`eqdrive_ros.ros.player`); see ``eqdrive-bag COMMAND --help``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from eqdrive_ros import __version__
from eqdrive_ros.bags.errors import BagError
from eqdrive_ros.data.errors import DataError
from eqdrive_ros.errors import CheckpointError, UsageError

LOG = logging.getLogger("eqdrive-bag")

EPILOG = """\
examples:
  eqdrive-bag convert ../shared/data/argoverse1/forecasting -o bags/av1 --map ../shared/data/argoverse1/hd_map
  eqdrive-bag convert scenes/ -o all.bag --map navmap/ --concat
  eqdrive-bag replay all.bag --offline --record all.predictions        # deterministic, fast
  eqdrive-bag replay all.bag --spawn --record live.predictions          # over DDS, real node, real time
  eqdrive-bag replay all.bag --spawn --lockstep --record live.predictions  # over DDS, each step answered
  eqdrive-bag score all.predictions --input all.bag --json score.json
  eqdrive-bag plot all.predictions --input all.bag -o scenes.png
"""


def _convert(args: argparse.Namespace) -> int:
    from eqdrive_ros.bags.converter import convert

    t0 = time.perf_counter()
    result = convert(args.inputs, args.output, args.map, concat=args.concat, progress=not args.no_progress)
    took = time.perf_counter() - t0
    where = args.output if args.concat else f"{len(result.bags)} bags under {args.output}"
    print(f"converted {result.scenes} scenes ({result.messages:,} messages) into {where} in {took:.1f} s"
          f" ({result.scenes / max(took, 1e-9):.1f} scenes/s)")
    for skipped in result.skipped:
        print(f"skipped {skipped.path}: {skipped.reason}", file=sys.stderr)
    return 1 if result.skipped else 0


def _default_record(bag: Path) -> Path:
    return bag.parent / f"{bag.name}.predictions"


def _replay(args: argparse.Namespace) -> int:
    record = args.record or _default_record(args.bag)
    if args.rate is not None and not args.rate > 0:
        raise UsageError("--rate must be > 0")
    if args.lockstep and args.rate is not None:
        raise UsageError("--lockstep paces the bag by the predictor's answers: leave out --rate")
    if args.offline:
        return _replay_offline(args, record)
    if args.ticks != "all":
        raise UsageError("--ticks applies to --offline only (over DDS the node's own timer ticks)")
    from eqdrive_ros.ros.player import PlayConfig, play

    ros_args = ["--params-file", str(args.params_file)] if args.params_file else []
    if args.model:
        ros_args += ["-p", f"model_path:={args.model}"]
    if (args.params_file or args.model) and not args.spawn:
        raise UsageError("--params-file/--model configure a spawned predictor: add --spawn")
    log = record.parent / f"{record.name}.predictor.log" if args.spawn else None
    stats = play(args.bag, record, record_paths=args.record_paths, spawn=args.spawn, predictor_args=ros_args,
                 cfg=PlayConfig(rate=args.rate or 1.0, lockstep=args.lockstep), progress=not args.no_progress,
                 predictor_log=log)
    print(f"played {stats.published:,} messages ({stats.bag_s:.1f} s of bag time) in {stats.wall_s:.1f} s; "
          f"recorded {stats.recorded:,} outputs into {record}")
    return 0


def _replay_offline(args: argparse.Namespace, record: Path) -> int:
    import torch

    from eqdrive_ros.bags.offline import replay_offline
    from eqdrive_ros.bags.reader import SceneBag
    from eqdrive_ros.bags.topics import PATHS, PREDICTIONS
    from eqdrive_ros.bags.writer import BagWriter
    from eqdrive_ros.core.params import check_model, defaults, load_params_file, offline_core_config
    from eqdrive_ros.core.predictor_core import PredictorCore
    from eqdrive_ros.history_routing import forecaster_from_params

    if args.rate is not None or args.lockstep:
        raise UsageError(f"{'--rate' if args.rate is not None else '--lockstep'} applies to DDS replay; "
                         "--offline runs as fast as the CPU allows")
    if args.spawn:
        raise UsageError("--spawn starts a node for DDS replay; --offline runs the node's logic in-process")
    values = load_params_file(args.params_file) if args.params_file else defaults()
    if values["torch_threads"]:
        torch.set_num_threads(int(values["torch_threads"]))
    forecaster, model = forecaster_from_params(values, args.model)
    check_model(values, forecaster.model.cfg.t_in, model)
    if values["cycle_budget_ms"] > 0:
        LOG.info("--offline runs without cycle_budget_ms (%g): every agent up to max_agents by the model",
                 values["cycle_budget_ms"])
    core = PredictorCore(forecaster, offline_core_config(values))
    t0 = time.perf_counter()
    topics = [PREDICTIONS] + ([PATHS] if args.record_paths else [])
    with SceneBag(args.bag) as bag, BagWriter(record, topics, recording=True) as writer:
        stats = replay_offline(bag, core, writer, ticks=args.ticks, record_paths=args.record_paths,
                               progress=not args.no_progress, rate_hz=values["rate_hz"])
    took = time.perf_counter() - t0
    print(f"replayed {stats.messages:,} messages of {stats.scenes} scenes offline: {stats.cycles} cycles, "
          f"{stats.predicted_agents:,} agent predictions in {took:.1f} s; recorded into {record}")
    if stats.reused_agents or stats.cheap_agents:
        print(f"more agents than max_agents / cycle_budget_ms allow: {stats.reused_agents:,} agent forecasts were "
              f"recent model forecasts (marked 'prev'), {stats.cheap_agents:,} constant velocity (marked 'cv')")
    if stats.dropped:
        print(f"dropped input by reason: {stats.dropped}", file=sys.stderr)
    return 0


def _score(args: argparse.Namespace) -> int:
    from eqdrive_ros.bags.scoring import score

    report = score(args.recorded, args.input, progress=not args.no_progress)
    print(report.markdown())
    if args.json:
        report.write_json(args.json)
    if args.csv:
        report.report.write_csv(args.csv)
    return 0


def _plot(args: argparse.Namespace) -> int:
    from eqdrive_ros.bags.plotting import plot_scenes

    if args.limit < 1:
        raise UsageError("--limit must be >= 1")
    path = plot_scenes(args.recorded, args.input, args.output, limit=args.limit, scene_ids=args.scene,
                       progress=not args.no_progress)
    print(f"wrote {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="eqdrive-bag", description=__doc__.split("\n\n")[0],
                                epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    c = sub.add_parser("convert", help="Argoverse scenes -> rosbag2 MCAP bags",
                       description="Convert Argoverse 1 CSV scenes (with --map: centerlines from the map) and "
                       "Argoverse 2 scenario folders (their own map) into rosbag2 MCAP bags: /clock, the tracks "
                       "(nav_msgs/Odometry), the centerlines (latched MarkerArray) and a scene-info topic. One bag "
                       "per scene under OUT, or one bag OUT with --concat.")
    c.add_argument("inputs", nargs="+", type=Path, metavar="INPUT", help="scene files, scenario folders, or folders of them")
    c.add_argument("-o", "--output", type=Path, required=True, metavar="OUT", help="output folder (or bag with --concat)")
    c.add_argument("--map", type=Path, metavar="MAP_DIR",
                   help="map folder: Argoverse 1 HD map (lane centerlines GeoJSON or vector-map XML) or the "
                   "road-level navmap (<CITY>.json), detected from the files")
    c.add_argument("--concat", action="store_true", help="all scenes back to back in one bag")
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    c.set_defaults(run=_convert)

    r = sub.add_parser("replay", help="play a bag through the predictor and record its outputs",
                       description="Play BAG into the predictor and record ~/output/predictions into an MCAP. "
                       "Over DDS (default): into a running predictor started with use_sim_time:=true, or one "
                       "started here with --spawn, paced by bag time and publishing /clock. With --offline: the "
                       "node's logic in-process at exact 0.1 s ticks (no DDS), deterministic and fast.")
    r.add_argument("bag", type=Path, metavar="BAG")
    r.add_argument("--record", type=Path, metavar="OUT", help="recording to write (default: BAG.predictions beside BAG)")
    r.add_argument("--record-paths", action="store_true", help="also record ~/output/paths (6 per agent and cycle)")
    r.add_argument("--offline", action="store_true",
                   help="no DDS: run the node logic in-process (without cycle_budget_ms: no deadline here)")
    r.add_argument("--ticks", choices=("all", "scored"), default="all",
                   help="--offline: a cycle every 0.1 s (all) or only at each scene's observation end (scored; "
                   "same scores, much faster)")
    r.add_argument("--rate", type=float, help="DDS replay speed (bag seconds per second, default 1)")
    r.add_argument("--lockstep", action="store_true",
                   help="DDS: advance bag time as soon as the predictor answered each step (instead of real time): "
                   "every step predicted on its complete input whatever the machine's speed, so the recording "
                   "scores like --offline (a --spawn'ed predictor runs without cycle_budget_ms for it; start a "
                   "running one with -p cycle_budget_ms:=0.0)")
    r.add_argument("--spawn", action="store_true", help="DDS: start a predictor for the replay (stopped after)")
    r.add_argument("--params-file", type=Path, help="predictor parameters (YAML, as for the node)")
    r.add_argument("--model", type=Path, help="checkpoint (default: the shipped model)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.set_defaults(run=_replay)

    s = sub.add_parser("score", help="score a recording against its input bag",
                       description="For each scene of the input bag, the recorded prediction made at the end of "
                       "its observation for its focal agent, scored against the bag's own future steps with the "
                       "metric code of eqdrive-eval.")
    s.add_argument("recorded", type=Path, metavar="RECORDED")
    s.add_argument("--input", type=Path, required=True, metavar="BAG", help="the bag that was replayed")
    s.add_argument("--json", type=Path, help="write the summary (and the scenes not scored) as JSON")
    s.add_argument("--csv", type=Path, help="write per-scene metrics as CSV")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(run=_score)

    g = sub.add_parser("plot", help="figure of replayed scenes",
                       description="A panel per scene: lanes, histories, ground truth and the 6 predictions "
                       "shaded by probability.")
    g.add_argument("recorded", type=Path, metavar="RECORDED")
    g.add_argument("--input", type=Path, required=True, metavar="BAG")
    g.add_argument("-o", "--output", type=Path, required=True, metavar="PNG")
    g.add_argument("--limit", type=int, default=6, help="panels at most, without --scene (default 6)")
    g.add_argument("--scene", action="append", metavar="ID", help="plot this scene (repeatable)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    g.set_defaults(run=_plot)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    try:
        return args.run(args)
    except (UsageError, DataError, BagError, CheckpointError) as exc:
        print(f"eqdrive-bag: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # e.g. --json into a folder, a read-only output folder
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"eqdrive-bag: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("eqdrive-bag: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
