"""What the package's ROS executables share (``eqdrive_ros.ros.executable``): the exit
codes of ``run_executable`` and the quick process exit after it. Each case runs in its
own Python process, as the executables do (rclpy's default context, signal handlers)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

pytest.importorskip("rclpy")

PRELUDE = """\
import logging, sys
import rclpy
from rclpy.executors import SingleThreadedExecutor
from eqdrive_ros.ros.executable import StartupError, exit_process, run_executable
"""


def _run(body: str) -> subprocess.CompletedProcess:
    code = PRELUDE + textwrap.dedent(body)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def test_sigint_between_the_nodes_start_and_its_spin_is_a_clean_exit() -> None:
    """SIGINT shuts the context down; landing after the node was made and before its spin,
    it once made ``rclpy.spin`` fail to create its executor on the dead context (a
    traceback and exit 1 when a test stopped the map server that early): exit 0."""
    proc = _run("""
        def spin(node, executor):
            node.context.shutdown()  # what rclpy's SIGINT handler does: rcl_shutdown of this context
            rclpy.spin(node, executor=executor)
        sys.exit(run_executable("t", lambda: rclpy.create_node("eqdrive_test_early_sigint"), spin, ["t"]))
    """)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr


def test_sigint_while_the_node_starts_is_a_clean_exit() -> None:
    """The node's start (a model, a map: seconds) meets the SIGINT: creating its next
    entity fails on the shut-down context; exit 0, no traceback."""
    proc = _run("""
        from std_msgs.msg import String

        def make():
            node = rclpy.create_node("eqdrive_test_sigint_in_start")
            node.context.shutdown()  # SIGINT, while the node is still being built
            node.create_publisher(String, "x", 10)
            return node
        sys.exit(run_executable("t", make, lambda node, executor: None, ["t"]))
    """)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_failure_while_running_is_not_taken_for_a_shutdown() -> None:
    proc = _run("""
        def spin(node, executor):
            raise RuntimeError("a real bug")
        run_executable("t", lambda: rclpy.create_node("eqdrive_test_bug"), spin, ["t"])
    """)
    assert proc.returncode == 1 and "RuntimeError: a real bug" in proc.stderr


def test_startup_error_is_one_fatal_line_and_exit_1() -> None:
    proc = _run("""
        def make():
            raise StartupError("parameter rate_hz: 0 is outside [0.1, 50]")
        exit_process(run_executable("eqdrive_test_fatal", make, lambda node, executor: None, ["t"]))
    """)
    assert proc.returncode == 1
    assert proc.stderr.strip() == "[FATAL] [eqdrive_test_fatal]: parameter rate_hz: 0 is outside [0.1, 50]"


def test_exit_process_flushes_and_keeps_the_code() -> None:
    proc = _run("""
        logging.basicConfig(level=logging.INFO, stream=sys.stderr)
        print("to stdout", end="")
        logging.getLogger("t").info("to the log")
        exit_process(3)
    """)
    assert proc.returncode == 3
    assert proc.stdout == "to stdout" and "to the log" in proc.stderr
