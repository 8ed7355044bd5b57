"""colcon builds the package in a ROS 2 workspace, as the README's colcon recipe does.

The package's files are copied into a temporary workspace ``ws/src/eqdrive_ros`` and built
with colcon from PyPI (``requirements-test.txt``): with ``--symlink-install`` and with a plain
install. The tests check the ament layout colcon produced, that the symlink install really
links to the sources (setuptools >= 80 makes colcon fall back to a copy without a word), and
start the installed node, from a shell that sourced ``install/setup.bash``, with the installed
params file. A venv made by the Makefile inside a workspace is not crawled (``COLCON_IGNORE``).
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
PKG = "eqdrive_ros"
VENV = Path(sys.prefix)
VENV_BIN = VENV / "bin"
COLCON = shutil.which("colcon", path=str(VENV_BIN))

pytestmark = [
    pytest.mark.skipif(COLCON is None, reason=f"colcon is not installed in {VENV} "
                       "(pip install -r requirements-test.txt installs the pinned colcon)"),
    pytest.mark.skipif(shutil.which("git") is None, reason="git is needed to list the package's files"),
]

# colcon-ros says this about a venv on AMENT_PREFIX_PATH (the pip ROS wheels are not a colcon
# install prefix). Expected with the venv workflow; any other warning fails the test.
KNOWN_WARNING = re.compile(r"WARNING:colcon\.colcon_ros\.prefix_path\.ament:The path '[^']*' in the environment "
                           r"variable AMENT_PREFIX_PATH doesn't contain any 'local_setup\.\*' files\.")
NEVER_COPIED = (".venv/", "runs/", "build/", "install/", "log/")
READY = re.compile(r"\]: model (\S+) \([\d,]+ parameters\); frame 'map', 10(\.0)? Hz")


def _env(colcon_home: Path, **extra: str) -> dict[str, str]:
    """The environment `make` gives (venv first on PATH, AMENT_PREFIX_PATH = the venv)."""
    env = dict(os.environ)
    # Set on the development machines; with it setuptools warns "byte-compiling is disabled"
    # on stderr, which a user's build does not do.
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    for name in ("COLCON_PREFIX_PATH", "COLCON_CURRENT_PREFIX", "COLCON_DEFAULTS_FILE"):
        env.pop(name, None)
    env.update(
        PATH=f"{VENV_BIN}{os.pathsep}{env.get('PATH', '')}",
        VIRTUAL_ENV=str(VENV),
        AMENT_PREFIX_PATH=str(VENV),
        COLCON_HOME=str(colcon_home),  # no defaults.yaml of the user's ~/.colcon
    )
    env.update(extra)
    return env


def _copy_package(dst: Path) -> list[str]:
    """Copy what a clone holds: the files git knows (tracked, or new and not ignored), plus
    the shipped models. Ignored files (.venv, runs/, build/, egg-info) are never copied."""
    listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                            cwd=REPO_ROOT, capture_output=True, check=True, timeout=60).stdout.decode()
    files = {f for f in listed.split("\0") if f}
    files |= {p.relative_to(REPO_ROOT).as_posix() for p in (REPO_ROOT / "models").glob("*.pt")}
    copied = []
    for rel in sorted(files):
        src = REPO_ROOT / rel
        if rel.startswith(NEVER_COPIED) or not src.is_file():  # deleted in the working tree
            continue
        (dst / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst / rel)
        copied.append(rel)
    return copied


def _colcon(ws: Path, env: dict[str, str], *args: str, timeout: float = 180) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(COLCON), *args], cwd=ws, env=env, capture_output=True, text=True, timeout=timeout)


def _assert_clean_build(result: subprocess.CompletedProcess[str]) -> None:
    output = f"--- stdout\n{result.stdout}\n--- stderr\n{result.stderr}"
    assert result.returncode == 0, output
    assert "Summary: 1 package finished" in result.stdout, output
    # colcon's summary names every package whose build wrote to stderr (setuptools warnings
    # about tests_require, setup.py install/develop deprecation, ...).
    assert "stderr output" not in result.stdout, output
    unexpected = [line for line in result.stderr.splitlines() if line.strip() and not KNOWN_WARNING.search(line)]
    assert not unexpected, output
    assert not re.search(r"deprecat|tests_require|falling back", result.stdout + result.stderr, re.I), output


def _site_packages(install: Path) -> Path:
    found = sorted((install / PKG / "lib").glob("python3*/site-packages"))
    assert len(found) == 1, f"expected one site-packages under {install / PKG / 'lib'}: {found}"
    return found[0]


def _sourced(install: Path, script: str) -> list[str]:
    """A bash command that sources the workspace like a user does, then runs ``script``."""
    return ["bash", "-c", f"source {shlex.quote(str(install / 'setup.bash'))} && {script}"]


@dataclass
class Workspace:
    root: Path
    src: Path
    env: dict[str, str]
    symlink: subprocess.CompletedProcess[str]  # colcon build --symlink-install -> install/
    copy: subprocess.CompletedProcess[str]  # colcon build (plain) -> install-copy/

    @property
    def install(self) -> Path:
        return self.root / "install"


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    root = tmp_path_factory.mktemp("colcon") / "ws"
    src = root / "src" / PKG
    copied = _copy_package(src)
    assert "package.xml" in copied and "models/eqdrive_av1.pt" in copied
    env = _env(root.parent / "colcon_home")
    common = ["build", "--packages-select", PKG, "--event-handlers", "console_direct-", "desktop_notification-"]
    symlink = _colcon(root, env, *common, "--symlink-install")
    copy = _colcon(root, env, *common, "--build-base", "build-copy", "--install-base", "install-copy")
    return Workspace(root, src, env, symlink, copy)


def test_colcon_builds_without_warnings(workspace: Workspace) -> None:
    _assert_clean_build(workspace.symlink)
    _assert_clean_build(workspace.copy)


@pytest.mark.parametrize("install_base", ["install", "install-copy"])
def test_install_has_the_ament_layout(workspace: Workspace, install_base: str) -> None:
    prefix = workspace.root / install_base / PKG
    predictor = prefix / "lib" / PKG / "predictor"
    assert predictor.is_file() and os.access(predictor, os.X_OK), f"{predictor}: `ros2 run {PKG} predictor` would fail"
    share = prefix / "share" / PKG
    for rel in ("package.xml", "config/predictor.yaml", "models/eqdrive_av1.pt", "models/eqdrive_av1_short.pt"):
        assert (share / rel).is_file(), f"{share / rel} missing"
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / PKG).is_file()
    assert (workspace.root / install_base / "setup.bash").is_file()


def _link_targets(site: Path) -> list[Path]:
    """Where the installed package entries of site-packages point to (symlinks, egg-links, .pth)."""
    targets = []
    for entry in site.glob("eqdrive*"):
        if entry.is_symlink():
            targets.append(entry.resolve())
        elif entry.suffix in (".egg-link", ".pth"):
            for line in entry.read_text().splitlines():
                if line.strip() and not line.startswith(("#", "import ")) and line.strip() != ".":
                    base = Path(line.strip())
                    targets.append((base / PKG).resolve() if (base / PKG).exists() else base.resolve())
    return targets


def test_symlink_install_links_to_the_sources(workspace: Workspace) -> None:
    src_pkg = (workspace.src / PKG).resolve()
    targets = _link_targets(_site_packages(workspace.install))
    assert src_pkg in targets, f"--symlink-install fell back to a copy (setuptools >= 80?): {targets}"
    assert (workspace.install / PKG / "share" / PKG / "config" / "predictor.yaml").resolve() == \
        (workspace.src / "config" / "predictor.yaml").resolve()
    # ... and the plain install really is a copy (so the check above means something).
    site = _site_packages(workspace.root / "install-copy")
    assert (site / PKG / "__init__.py").is_file() and not (site / PKG).is_symlink()
    assert not _link_targets(site)
    # A sourced workspace imports the package from the workspace's sources, not the venv's.
    code = "import os, eqdrive_ros; print(os.path.realpath(eqdrive_ros.__file__))"
    out = subprocess.run(_sourced(workspace.install, f"python3 -c {shlex.quote(code)}"), env=workspace.env,
                         cwd=workspace.root, capture_output=True, text=True, timeout=60)  # not the repo: -c imports from cwd
    assert out.returncode == 0, out.stderr
    assert Path(out.stdout.strip()) == src_pkg / "__init__.py"


def test_installed_tools_find_the_installed_share_dir(workspace: Workspace) -> None:
    eqdrive = workspace.install / PKG / "lib" / PKG / "eqdrive"
    out = subprocess.run(_sourced(workspace.install, f"{shlex.quote(str(eqdrive))} info"), env=workspace.env,
                         cwd=workspace.root, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    share = workspace.install / PKG / "share" / PKG
    assert f"share dir:       {share}\n" in out.stdout
    assert f"default model:   {share / 'models' / 'eqdrive_av1.pt'}\n" in out.stdout  # "(missing)" otherwise
    assert f"short history:   {share / 'models' / 'eqdrive_av1_short.pt'}\n" in out.stdout
    assert f"default params:  {share / 'config' / 'predictor.yaml'}\n" in out.stdout


def test_installed_node_starts_with_the_installed_params_and_stops_on_sigint(
        workspace: Workspace, tiny_model: Path, tmp_path: Path) -> None:
    # What `ros2 run eqdrive_ros predictor --ros-args --params-file $(ros2 pkg prefix
    # eqdrive_ros)/share/...` runs (`ros2 pkg prefix` is get_package_prefix; no ros2 CLI here).
    prefix_cmd = ("python3 -c 'from ament_index_python.packages import get_package_prefix as p; "
                  "print(p(\"eqdrive_ros\"))'")
    script = (f'prefix="$({prefix_cmd})" && exec "$prefix/lib/{PKG}/predictor" --ros-args '
              f'--params-file "$prefix/share/{PKG}/config/predictor.yaml" '
              f'-p model_path:={shlex.quote(str(tiny_model))} -r __ns:=/colcon_test')
    env = dict(workspace.env, ROS_LOG_DIR=str(tmp_path / "roslog"))
    for name, default in (("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST"), ("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")):
        env.setdefault(name, default)
    env.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 100 + 1))
    log_path = tmp_path / "node.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen(_sourced(workspace.install, script), env=env, cwd=workspace.root, stdout=log,
                                stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 45
        while time.monotonic() < deadline and proc.poll() is None and not READY.search(log_path.read_text()):
            time.sleep(0.1)
        output = log_path.read_text()
        assert proc.poll() is None, f"the node exited with {proc.returncode}:\n{output}"
        ready = READY.search(output)
        assert ready, f"no ready line within 45 s:\n{output}"
        assert Path(ready.group(1)) == tiny_model
        start = time.monotonic()
        proc.send_signal(signal.SIGINT)  # bash exec'd the node: the signal reaches it
        code = proc.wait(timeout=10)
        seconds = time.monotonic() - start
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    output = log_path.read_text()
    assert code == 0, output
    assert seconds < 5.0, f"SIGINT took {seconds:.1f} s"
    assert "Traceback" not in output and "[FATAL]" not in output and "ERROR" not in output, output


@pytest.mark.skipif(shutil.which("make") is None, reason="make is needed to create the venv the Makefile's way")
def test_makefile_venv_in_a_workspace_is_not_crawled(workspace: Workspace, tmp_path: Path) -> None:
    """The Makefile marks its venv with COLCON_IGNORE. colcon skips dot-directories anyway, so
    `.venv` is safe; a venv with a plain name (`make VENV=venv`) carries share/*/package.xml of
    the ROS wheels and of eqdrive_ros itself: colcon would refuse the duplicate package."""
    assert not (REPO_ROOT / "COLCON_IGNORE").exists() and not (workspace.src / "COLCON_IGNORE").exists(), \
        "the package itself must not be ignored by colcon"
    ws = tmp_path / "ws"
    (ws / "src").mkdir(parents=True)
    (ws / "src" / PKG).symlink_to(workspace.src)
    venv = ws / "venv"
    made = subprocess.run(["make", "-C", str(REPO_ROOT), f"VENV={venv}", f"{venv}/bin/python"], env=workspace.env,
                          capture_output=True, text=True, timeout=180)
    assert made.returncode == 0, made.stdout + made.stderr
    assert (venv / "COLCON_IGNORE").is_file(), "the Makefile's $(PY) rule must touch $(VENV)/COLCON_IGNORE"
    # What `make install` puts there next: the ament layout (and the ROS wheels' share dirs).
    (venv / "share" / PKG).mkdir(parents=True)
    shutil.copy2(workspace.src / "package.xml", venv / "share" / PKG / "package.xml")

    listed = _colcon(ws, workspace.env, "list", timeout=60)
    assert listed.returncode == 0, listed.stderr
    assert listed.stdout.split() == [PKG, f"src/{PKG}", "(ros.ament_python)"], listed.stdout
    (venv / "COLCON_IGNORE").unlink()  # the control: without the marker colcon finds it twice
    listed = _colcon(ws, workspace.env, "list", timeout=60)
    assert f"venv/share/{PKG}" in listed.stdout, listed.stdout
