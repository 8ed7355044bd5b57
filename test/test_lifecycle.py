"""The predictor as a ROS 2 managed node (``-p managed:=true``), over real DDS on localhost.

The node runs as a subprocess through its installed executable; the test drives it with
real lifecycle service clients (lifecycle_msgs/srv GetState, ChangeState,
GetAvailableTransitions), as ``ros2 lifecycle set`` or a lifecycle manager would.
"""

from __future__ import annotations

import gc
import time
import weakref
from pathlib import Path

import numpy as np
import pytest
import rclpy
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetAvailableTransitions, GetState
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter

from eqdrive_ros.client import decode_predictions
from ros_harness import NodeProcess, RosHarness
from test_node import NS, START_TIMEOUT, TOPIC, Client

CALL_TIMEOUT = 30.0  # configure loads and warms the model before it answers
QUIET_S = 1.5  # > 10 periods at 10 Hz and a diagnostics period
RESEND_S = 2.0  # a request without effect is sent again after so long without a reply
NO_TRANSITION = 255  # a transition id no state has: refused, no effect


class Lifecycle:
    """Service clients for one managed node's lifecycle services."""

    def __init__(self, harness: RosHarness, node: str) -> None:
        self.h = harness
        n = harness.node
        self.get_state_client = n.create_client(GetState, f"{node}/get_state")
        self.change_state_client = n.create_client(ChangeState, f"{node}/change_state")
        self.transitions_client = n.create_client(GetAvailableTransitions, f"{node}/get_available_transitions")

    def wait_ready(self) -> bool:
        """The services are discovered and each client has had a reply.

        ``service_is_ready`` only says that the server's request reader is matched; the
        reply can still be dropped if the server has not yet matched this client's reply
        reader (Fast DDS waits 100 ms for it: ros2/rmw_fastrtps#392, #418). So each client
        is sent a request without effect, again until one reply arrives; after it the
        reply path is matched and the real calls are sent once."""
        clients = (self.get_state_client, self.change_state_client, self.transitions_client)
        if not self.h.spin_until(lambda: all(c.service_is_ready() for c in clients), START_TIMEOUT):
            return False
        no_such_transition = ChangeState.Request(transition=Transition(id=NO_TRANSITION))
        for client, request in ((self.get_state_client, GetState.Request()),
                                (self.transitions_client, GetAvailableTransitions.Request()),
                                (self.change_state_client, no_such_transition)):
            self._call(client, request, resend_s=RESEND_S)
        return True

    def _call(self, client, request, resend_s: float | None = None):
        """One reply within CALL_TIMEOUT; ``resend_s``: send again after so long without
        one (only for requests without effect)."""
        deadline = time.monotonic() + CALL_TIMEOUT
        while True:
            future = client.call_async(request)
            wait = deadline - time.monotonic() if resend_s is None else min(resend_s, deadline - time.monotonic())
            if self.h.spin_until(future.done, max(wait, 0.0)):
                return future.result()
            client.remove_pending_request(future)
            assert time.monotonic() < deadline, f"no reply from {client.srv_name}"

    def state(self) -> str:
        return self._call(self.get_state_client, GetState.Request()).current_state.label

    def transitions(self) -> list[str]:
        reply = self._call(self.transitions_client, GetAvailableTransitions.Request())
        return [t.transition.label for t in reply.available_transitions]

    def change(self, transition_id: int = 0, label: str = "") -> bool:
        request = ChangeState.Request(transition=Transition(id=transition_id, label=label))
        return self._call(self.change_state_client, request).success


def _managed(tmp_path: Path, ns: str, *params: str) -> tuple[NodeProcess, RosHarness, Lifecycle]:
    args = [a for p in ("managed:=true", "backend:=torch", *params) for a in ("-p", p)]
    proc = NodeProcess(*args, "-r", f"__ns:=/{ns}", log=tmp_path / f"{ns}.log")
    harness = RosHarness(f"eqdrive_test_{ns}")
    lifecycle = Lifecycle(harness, f"/{ns}{TOPIC}")
    assert lifecycle.wait_ready(), proc.output()
    return proc, harness, lifecycle


def _stamps(client: Client, after: int, track: str) -> set[int]:
    return {decode_predictions(p).stamp_ns for p in client.predictions[after:] if track in {m.ns for m in p.markers}}


def test_lifecycle_transitions_drive_the_node(tiny_model: Path, tmp_path: Path) -> None:
    proc, harness, lc = _managed(tmp_path, "lifecycle", f"model_path:={tiny_model}", "track_timeout_s:=30.0")
    client = Client(harness, prefix=f"/lifecycle{TOPIC}")
    try:
        # Starts unconfigured: no model, no subscriptions, nothing published.
        assert lc.state() == "unconfigured"
        assert "configure" in lc.transitions() and "activate" not in lc.transitions()
        harness.spin_for(0.5)
        assert client.tracks.get_subscription_count() == 0 and not client.predictions
        # A transition the state does not have is refused, by id too (rclpy alone would die: ros2/rclpy#1209).
        assert not lc.change(Transition.TRANSITION_ACTIVATE) and not lc.change(label="activate")
        assert proc.alive() and lc.state() == "unconfigured"

        # configure: model loaded, subscribed, inputs buffer, still no output.
        assert lc.change(Transition.TRANSITION_CONFIGURE)
        assert lc.state() == "inactive"
        assert set(lc.transitions()) >= {"activate", "cleanup", "shutdown"}
        assert harness.spin_until(lambda: client.tracks.get_subscription_count() > 0, 10.0)
        client.send_lanes({1: [(900.0, 500.0), (1300.0, 500.0)]})
        t0 = client.send_history(time.time_ns(), {"car": (1000.0, 500.0, 10.0, 0.0)})

        def diagnosed(**want: str):
            return lambda: all(client.last_diagnostics().get(k) == v for k, v in want.items())

        assert harness.spin_until(diagnosed(lifecycle_state="inactive", tracks="1", lanes="1"), 5.0), \
            client.last_diagnostics()
        harness.spin_for(QUIET_S)
        assert not client.predictions and not client.paths, "published while inactive"
        assert client.last_diagnostics()["cycles"] == "0"
        assert client.diagnostics[-1].status[0].message.startswith("inactive")

        # activate: the buffered history is predicted (nothing re-sent).
        assert lc.change(Transition.TRANSITION_ACTIVATE)
        assert lc.state() == "active"
        assert harness.spin_until(lambda: t0 in _stamps(client, 0, "car"), 10.0), proc.output()
        assert harness.spin_until(lambda: len(client.paths) >= 6, 5.0)
        assert harness.spin_until(diagnosed(lifecycle_state="active"), 5.0)

        # deactivate: the outputs stop, the inputs keep buffering.
        assert lc.change(Transition.TRANSITION_DEACTIVATE)
        assert lc.state() == "inactive"
        harness.spin_for(0.3)  # what was on the wire before the reply
        n_predictions, n_paths = len(client.predictions), len(client.paths)
        t1 = t0 + NS // 10
        client.send("car", t1, 1001.0, 500.0)  # one more step (10 m/s) while inactive, nothing else re-sent
        harness.spin_for(QUIET_S)
        assert len(client.predictions) == n_predictions and len(client.paths) == n_paths, "published while inactive"
        assert client.last_diagnostics()["lifecycle_state"] == "inactive"

        # activate again: that step is predicted with the history buffered before it.
        assert lc.change(Transition.TRANSITION_ACTIVATE)
        assert harness.spin_until(lambda: t1 in _stamps(client, n_predictions, "car"), 10.0), proc.output()
        pred = next(decode_predictions(p) for p in client.predictions[n_predictions:]
                    if decode_predictions(p).stamp_ns == t1 and "car" in {m.ns for m in p.markers})
        np.testing.assert_allclose(pred.xy[pred.track_ids.index("car"), :, 0], [[1001.0, 500.0]] * 6, atol=1e-6)

        # cleanup: model and subscriptions released; configure again works.
        assert lc.change(Transition.TRANSITION_DEACTIVATE)
        assert lc.change(Transition.TRANSITION_CLEANUP)
        assert lc.state() == "unconfigured"
        assert harness.spin_until(lambda: client.tracks.get_subscription_count() == 0, 10.0)
        assert lc.change(Transition.TRANSITION_CONFIGURE)
        assert lc.state() == "inactive"
        assert harness.spin_until(lambda: client.tracks.get_subscription_count() > 0, 10.0)
        assert lc.change(Transition.TRANSITION_ACTIVATE)
        before = len(client.predictions)
        t2 = client.send_history(time.time_ns(), {"again": (0.0, 0.0, 5.0, 0.0)})
        assert harness.spin_until(lambda: t2 in _stamps(client, before, "again"), 10.0), proc.output()

        # shutdown (from active): the process exits cleanly.
        assert lc.change(label="shutdown")
        code = proc.proc.wait(timeout=10.0)
    finally:
        harness.close()
        proc.stop()
    assert code == 0, proc.output()
    out = proc.output()
    assert "Traceback" not in out and "shutting down (from active)" in out, out


@pytest.mark.parametrize(
    "params, reason",
    [
        (["model_path:=/nonexistent/model.pt"], "cannot load the model"),
        (["backend:=tensorrt"], "parameter backend: 'tensorrt' is not one of"),
        (["rate_hz:=500.0"], "parameter rate_hz"),
    ],
    ids=["missing-model", "bad-backend", "out-of-range"],
)
def test_failed_configure_stays_unconfigured_and_says_why(params: list[str], reason: str, tiny_model: Path,
                                                          tmp_path: Path) -> None:
    if not any(p.startswith("model_path:=") for p in params):
        params = [f"model_path:={tiny_model}", *params]
    proc, harness, lc = _managed(tmp_path, "failing", *params)
    try:
        assert lc.state() == "unconfigured"
        assert not lc.change(Transition.TRANSITION_CONFIGURE)  # FAILURE, not an error or a crash
        assert proc.alive()
        assert lc.state() == "unconfigured"
        assert "configure" in lc.transitions()
        assert not lc.change(Transition.TRANSITION_CONFIGURE)  # the same again: still up
        assert proc.alive() and lc.state() == "unconfigured"
        assert lc.change(label="shutdown")  # from unconfigured
        code = proc.proc.wait(timeout=10.0)
    finally:
        harness.close()
        proc.stop()
    assert code == 0
    out = proc.output()
    failed = [line for line in out.splitlines() if "configure failed" in line]
    assert len(failed) == 2 and all(reason in line for line in failed), out  # one line per attempt
    assert "Traceback" not in out, out


def test_managed_is_a_read_only_parameter_resolved_like_the_node(tmp_path: Path) -> None:
    """``managed`` is read before the node exists, by rcl's own resolution: a params file
    with a wildcard key under a remapped namespace counts, a bad value is a start-up error."""
    from eqdrive_ros.ros.node import StartupError, managed_requested

    params = tmp_path / "p.yaml"
    params.write_text("/**/eqdrive_predictor:\n  ros__parameters:\n    managed: true\n")
    for args, expect in ([], False), (["--params-file", str(params), "-r", "__ns:=/x"], True), \
            (["-p", "eqdrive_predictor:managed:=true"], True), (["-p", "other_node:managed:=true"], False):
        context = rclpy.Context()
        rclpy.init(args=["predictor", "--ros-args", *args] if args else ["predictor"], context=context)
        try:
            assert managed_requested(context) is expect, args
        finally:
            rclpy.shutdown(context=context)
    context = rclpy.Context()
    rclpy.init(args=["predictor", "--ros-args", "-p", "managed:=maybe"], context=context)
    try:
        with pytest.raises(StartupError, match="managed"):
            managed_requested(context)
    finally:
        rclpy.shutdown(context=context)


def test_in_process_plain_node_is_unmanaged_and_cleanup_frees_the_model(tiny_model: Path) -> None:
    """managed:=false (default): the plain node as before, configured and publishing at
    construction, without lifecycle services. managed: nothing loaded until configure, and
    cleanup drops the model (no reference left) and stops the cycle thread."""
    from eqdrive_ros.core.params import PARAMS
    from eqdrive_ros.ros.node import ManagedPredictorNode, PredictorNode

    (managed,) = (p for p in PARAMS if p.name == "managed")
    assert managed.default is False and managed.description
    context = rclpy.Context()
    rclpy.init(context=context)
    overrides = [Parameter("model_path", value=str(tiny_model)), Parameter("backend", value="torch")]
    node = PredictorNode(context=context, parameter_overrides=overrides)
    try:
        assert node.get_parameter("managed").value is False
        assert node.describe_parameters(["managed"])[0].read_only
        assert node.core is not None and node._active
        assert not [s for s in node.services if s.srv_name.endswith("/change_state")]
        assert gc.get_freeze_count() > 0, "gc_freeze (default): the start-up objects are frozen"
    finally:
        node.destroy_node()
    assert node.core is None and node.worker is None
    assert gc.get_freeze_count() == 0, "destroy_node releases the freeze"
    unfrozen = PredictorNode(context=context, parameter_overrides=[*overrides, Parameter("gc_freeze", value=False)])
    try:
        assert unfrozen.core is not None and gc.get_freeze_count() == 0, "gc_freeze false: nothing frozen"
        assert unfrozen._gc_monitor._on_collect in gc.callbacks  # the pauses are reported either way
    finally:
        unfrozen.destroy_node()
    managed_node = ManagedPredictorNode(context=context, parameter_overrides=overrides)
    try:
        assert managed_node.core is None and not managed_node._active  # nothing loaded before configure
        assert managed_node.get_parameter("model_path").value == str(tiny_model)  # declared, visible
        assert [s for s in managed_node.services if s.srv_name.endswith("/change_state")]
        assert managed_node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        model = weakref.ref(managed_node.core.forecaster.model)
        worker = managed_node.worker
        assert gc.get_freeze_count() > 0
        assert managed_node.trigger_cleanup() == TransitionCallbackReturn.SUCCESS
        assert model() is None, "cleanup must free the model"
        assert gc.get_freeze_count() == 0
        assert managed_node.core is None and not worker._thread.is_alive()
        assert managed_node._gc_monitor._on_collect not in gc.callbacks, "cleanup removes the collector's monitor"
        gc.disable()  # configured again: only the freeze's own collection runs, before the monitor counts
        try:
            assert managed_node.trigger_configure() == TransitionCallbackReturn.SUCCESS
            assert gc.get_freeze_count() > 0
            assert gc.callbacks.count(managed_node._gc_monitor._on_collect) == 1
            assert managed_node._gc_monitor.take().collections == (0, 0, 0), \
                "the start-up collection is not reported as a pause"
        finally:
            gc.enable()
        assert managed_node.trigger_cleanup() == TransitionCallbackReturn.SUCCESS
        assert gc.get_freeze_count() == 0
        assert managed_node.trigger_shutdown() == TransitionCallbackReturn.SUCCESS
        assert managed_node.finished.done()
    finally:
        managed_node.destroy_node()
        rclpy.shutdown(context=context)
