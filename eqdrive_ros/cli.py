"""``eqdrive``: the package's umbrella command.

Each tool of the package also has its own executable (``predictor``, ``eqdrive-train``,
...); ``eqdrive`` reports the version and where the install's files are.
"""

from __future__ import annotations

import argparse
import sys

from eqdrive_ros import __version__
from eqdrive_ros.resources import default_model_path, default_params_path, share_dir


def _info(_: argparse.Namespace) -> int:
    """Print version and resolved install paths (what ``ros2 run`` would use)."""
    model = default_model_path()
    params = default_params_path()
    print(f"eqdrive_ros {__version__}")
    print(f"share dir:       {share_dir()}")
    print(f"default model:   {model}{'' if model.exists() else '  (missing)'}")
    print(f"default params:  {params}{'' if params.exists() else '  (missing)'}")
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_prefix

        print(f"ament prefix:    {get_package_prefix('eqdrive_ros')}")
    except ImportError:
        print("ament prefix:    ament_index_python not installed")
    except PackageNotFoundError:
        print("ament prefix:    not in the ament index (run `make install`)")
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
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
