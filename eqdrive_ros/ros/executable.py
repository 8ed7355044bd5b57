"""What the package's ROS executables share: read-only parameter descriptors from a
:class:`~eqdrive_ros.param_spec.Param` table, the start-up error, and ``main``'s
init / spin / clean exit (0 on SIGINT, 1 with one ``[FATAL]`` line on a start-up error),
and the executables' quick process exit after it (:func:`exit_process`)."""

from __future__ import annotations

import logging
import math
import os
import sys
from typing import Callable, NoReturn, TypeVar

import rclpy
from rclpy.exceptions import InvalidParameterTypeException
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node

from eqdrive_ros.param_spec import Param

DECIMAL_EXAMPLE = 49.0  # how to write a double whose default is unset (nan)
LOG_FORMAT = "[%(levelname)s] [%(name)s]: %(message)s"
N = TypeVar("N", bound=Node)


class StartupError(Exception):
    """The node cannot start or configure (bad parameter, missing model or map); the message says why."""


def descriptor(p: Param) -> ParameterDescriptor:
    """A read-only descriptor of ``p``: its type from the default, its range if any."""
    d = ParameterDescriptor(description=p.description, read_only=True)
    if isinstance(p.default, bool):
        d.type = ParameterType.PARAMETER_BOOL
    elif isinstance(p.default, int):
        d.type = ParameterType.PARAMETER_INTEGER
        if p.low is not None:
            d.integer_range = [IntegerRange(from_value=int(p.low), to_value=int(p.high), step=1)]
    elif isinstance(p.default, float):
        d.type = ParameterType.PARAMETER_DOUBLE
        if p.low is not None:
            d.floating_point_range = [FloatingPointRange(from_value=float(p.low), to_value=float(p.high), step=0.0)]
    else:
        d.type = ParameterType.PARAMETER_STRING
    return d


def declare_error(p: Param, exc: Exception) -> str:
    """A user's message for a parameter override rclpy would not declare (``exc``): for a
    double, how to write one (``-p name:=60`` is an integer to ROS, and rejected)."""
    if not isinstance(p.default, float) or not isinstance(exc, InvalidParameterTypeException):
        return f"parameter {p.name}: {exc}"  # e.g. out of its range: the message says so
    example = p.default if math.isfinite(p.default) else DECIMAL_EXAMPLE  # a default of nan: unset
    return f"parameter {p.name}: {exc} (write a decimal number, e.g. {p.name}:={example!r})"


def run_executable(node_name: str, make_node: Callable[[], N], spin: Callable[[N, Executor], None],
                   args: list[str] | None = None) -> int:
    """``rclpy.init``, an executor, ``make_node()``, ``spin(node, executor)``, then a clean
    shutdown. Returns the exit code: 0 after SIGINT or the spin's end, 1 (one line on
    stderr) on StartupError.

    The executor exists before the node: a SIGINT while the node starts (loading a model
    or a map takes seconds) shuts the context down, and an executor created after that
    fails on it (rclpy's half-built executor then prints a traceback as it is collected).
    """
    logging.basicConfig(level=logging.INFO, format=LOG_FORMAT)
    rclpy.init(args=args if args is not None else sys.argv)
    executor = SingleThreadedExecutor()
    node = None
    try:
        node = make_node()
        spin(node, executor)
    except StartupError as exc:
        print(f"[FATAL] [{node_name}]: {exc}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:  # rclpy's RCLError
        if rclpy.ok():
            raise
        # SIGINT shut the context down while the node was starting (creating one of its
        # entities failed on it): the same clean exit
    finally:
        context = node.context if node is not None else None
        executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
        if context is not None:
            # the rcl context and its DDS participant go now (the participant says goodbye to
            # its peers), not at the interpreter's finalization, which exit_process skips
            context.destroy()
    return 0


def exit_process(code: int) -> NoReturn:
    """End the executable's process with ``code`` once :func:`run_executable` returned (the
    node destroyed, rclpy shut down, its log files closed): logs and stdio are flushed,
    and Python's own finalization is skipped. That finalization (torch, ONNX Runtime and
    the DDS libraries tearing down) took 0.8 s of the predictor's 0.84 s from SIGINT to
    exit here, and 2.4 s on a slow machine: launch files and supervisors wait for it."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more to say
            pass
    os._exit(code)
