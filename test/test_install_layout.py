"""The ament layout is complete: the package resolves like `ros2 run` resolves it."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import eqdrive_ros
from eqdrive_ros import cli

REPO_ROOT = Path(__file__).resolve().parents[1]


def _exe_in_lib(prefix: Path, exe: str) -> Path:
    return prefix / "lib" / "eqdrive_ros" / exe


def test_version_is_single_sourced_from_package_xml() -> None:
    xml_version = re.search(r"<version>([^<]+)</version>", (REPO_ROOT / "package.xml").read_text())
    assert xml_version is not None
    assert eqdrive_ros.__version__ == xml_version.group(1)


def test_ament_index_resolves_installed_package() -> None:
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    prefix = Path(get_package_prefix("eqdrive_ros"))
    share = Path(get_package_share_directory("eqdrive_ros"))
    assert (share / "package.xml").is_file()
    assert (share / "config").is_dir()
    assert (share / "rviz" / "eqdrive.rviz").is_file()
    exe = _exe_in_lib(prefix, "eqdrive")
    assert os.access(exe, os.X_OK), f"{exe} missing: `ros2 run eqdrive_ros eqdrive` would fail"
    out = subprocess.run([str(exe), "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == f"eqdrive {eqdrive_ros.__version__}"


def test_cli_help_and_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0
    assert eqdrive_ros.__version__ in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        cli.main(["--help"])
    assert exc.value.code == 0
    assert "ros2 run eqdrive_ros predictor" in " ".join(capsys.readouterr().out.split())
    assert cli.main(["info"]) == 0
    assert "share dir:" in capsys.readouterr().out


def test_cli_unknown_command_is_a_usage_error() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "eqdrive_ros.cli", "frobnicate"], capture_output=True, text=True
    )
    assert out.returncode == 2
    assert "invalid choice" in out.stderr
    assert "Traceback" not in out.stderr


def test_wheel_install_has_the_ament_layout(tmp_path: Path) -> None:
    """A real `pip install` of the wheel into a fresh prefix gives the ros2-run layout."""
    if shutil.which("git") is None:
        pytest.skip("git is needed to copy the source tree")
    src = tmp_path / "src"
    # Build from a clean copy of the tracked + working files so build/ in the repo is untouched.
    shutil.copytree(
        REPO_ROOT,
        src,
        ignore=shutil.ignore_patterns(".venv", ".git", "build", "*.egg-info", "__pycache__", "runs", "cache"),
    )
    wheels = tmp_path / "wheels"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run(pip + ["wheel", "--no-deps", "--no-build-isolation", "-w", str(wheels), str(src)], check=True)
    (wheel,) = wheels.glob("eqdrive_ros-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    data = [n for n in names if ".data/data/" in n]
    assert any(n.endswith("share/ament_index/resource_index/packages/eqdrive_ros") for n in data)
    assert any(n.endswith("share/eqdrive_ros/package.xml") for n in data)
    assert any(n.endswith("lib/eqdrive_ros/eqdrive") for n in data)

    prefix = tmp_path / "prefix"
    subprocess.run(pip + ["install", "--no-deps", "--ignore-installed", "--prefix", str(prefix), str(wheel)], check=True)
    site = next(prefix.glob("lib/python3*/site-packages"))
    env = dict(os.environ, PYTHONPATH=str(site), AMENT_PREFIX_PATH=str(prefix))
    code = (
        "from ament_index_python.packages import get_package_prefix as g;"
        "print(g('eqdrive_ros'))"
    )
    resolved = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert Path(resolved.stdout.strip()) == prefix
    shim = _exe_in_lib(prefix, "eqdrive")
    out = subprocess.run([str(shim), "--version"], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert eqdrive_ros.__version__ in out.stdout


def test_cli_synth_writes_readable_scenes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from eqdrive_ros.data.directory import read_scenes

    assert cli.main(["synth", str(tmp_path / "d"), "--scenes", "3", "--gzip"]) == 0
    scenes, skipped = read_scenes(tmp_path / "d" / "scenes")
    assert len(scenes) == 3 and not skipped
    assert (tmp_path / "d" / "navmap" / "PIT.json").is_file()
    assert (tmp_path / "d" / "hd_map" / "PIT_lane_centerlines.geojson").is_file()
    assert cli.main(["synth", str(tmp_path / "e"), "--scenes", "0"]) == 2


def test_share_dir_resolves_without_ament_prefix_path() -> None:
    """A pip-installed venv works without sourcing anything (no traceback, right files)."""
    env = {k: v for k, v in os.environ.items() if k != "AMENT_PREFIX_PATH"}
    code = "from eqdrive_ros.resources import share_dir; print(share_dir())"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert (Path(out.stdout.strip()) / "package.xml").is_file()
    info = subprocess.run([sys.executable, "-m", "eqdrive_ros.cli", "info"], env=env, capture_output=True, text=True)
    assert info.returncode == 0 and "AMENT_PREFIX_PATH is not set" in info.stdout
