"""What ONNX Runtime's dynamic int8 quantisation does to the node's forward (figures, not asserts).

Takes the shipped model's exported focal graph (backends.py: the node's ONNX graph, from
the cache or exported once), and beside it:

* ``daz``: the same graph with ``session.set_denormal_as_zero`` (denormal floats as zero);
* ``no-gemm``: the same graph with every Gemm that has a constant weight rewritten as
  MatMul (+ Add for its bias). ONNX Runtime's quantiser (1.31) quantises a Gemm with
  ``transB`` 1 as a MatMul of the untransposed weight, and the quantised graph then fails
  to load ("Incompatible dimensions for matrix multiplication"); after this exact rewrite
  it quantises cleanly;
* ``int8``, ``int8-per-channel``: ``quantize_dynamic`` of that graph's MatMuls with a
  constant weight (int8 weights, activations quantised per call: MatMulInteger);
* ``int8-scorer``: only the goal scorer's 128 x 128 layer (its two MatMuls, lane and grid
  proposals: the widest kernels of the graph, ~15 % of its time in a profile), per channel.

Times each on the node's batch of real Argoverse 1 agents (bench_routing.py), interleaved
in one run, one thread, and prints how far each one's trajectories are from the float
graph's (a mode moved by more than 1e-3 m means its goal changed: the parity the node's
backends keep, test_backends.py).

    PYTHONPATH=bench .venv/bin/python bench/bench_quantize.py [--agents 128] [--repeats 25]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bench_routing import DATA, node_batch
from eqdrive_ros.backends import OnnxBackend
from eqdrive_ros.inference import Forecaster
from eqdrive_ros.resources import default_model_path

GOAL_MOVED_M = 1e-3  # a mode's path differing by more than this: another goal was chosen


def gemms_as_matmuls(src: Path, dst: Path) -> int:
    """Rewrite every Gemm with a constant B (transA 0, alpha 1) as MatMul (B transposed once
    if transB) plus Add for a bias C with beta 1; returns how many were rewritten."""
    import onnx
    from onnx import helper, numpy_helper

    model = onnx.load(str(src))
    del model.graph.value_info[:]  # stale after the rewrite; the quantiser infers them again
    weights = {w.name: w for w in model.graph.initializer}
    transposed: dict[str, str] = {}
    nodes, rewritten = [], 0
    for node in model.graph.node:
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        bias = len(node.input) > 2 and bool(node.input[2]) and attrs.get("beta", 1.0) != 0.0
        if (node.op_type != "Gemm" or node.input[1] not in weights or attrs.get("transA", 0)
                or attrs.get("alpha", 1.0) != 1.0 or (bias and attrs.get("beta", 1.0) != 1.0)):
            nodes.append(node)
            continue
        w = node.input[1]
        if attrs.get("transB", 0):
            if w not in transposed:
                arr = numpy_helper.to_array(weights[w]).T.copy()
                transposed[w] = f"{w}_T"
                model.graph.initializer.append(numpy_helper.from_array(arr, transposed[w]))
            w = transposed[w]
        out = f"{node.output[0]}_mm" if bias else node.output[0]
        nodes.append(helper.make_node("MatMul", [node.input[0], w], [out], name=f"{node.name}_mm"))
        if bias:
            nodes.append(helper.make_node("Add", [out, node.input[2]], [node.output[0]], name=f"{node.name}_add"))
        rewritten += 1
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    onnx.save(model, str(dst))
    return rewritten


SCORER_WEIGHT = "model.goal_decoder.score.1.weight"  # the scorer's hidden layer (model/goal_decoder.py)


def matmuls_of(path: Path, weight_prefix: str) -> list[str]:
    """Names of the MatMul nodes whose constant weight's name starts with ``weight_prefix``."""
    import onnx

    return [n.name for n in onnx.load(str(path)).graph.node
            if n.op_type == "MatMul" and n.input[1].startswith(weight_prefix)]


def quantised(src: Path, dst: Path, per_channel: bool, nodes: list[str] | None = None) -> None:
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    quantize_dynamic(str(src), str(dst), op_types_to_quantize=["MatMul"], weight_type=QuantType.QInt8,
                     per_channel=per_channel, nodes_to_quantize=nodes or [],
                     extra_options={"MatMulConstBOnly": True, "DefaultTensorType": onnx.TensorProto.FLOAT})


def session(path: Path, **config: str):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = 1, 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")  # as backends.py
    for key, value in config.items():
        opts.add_session_config_entry(key, value)
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def node_feed(agents: int, data: Path, map_dir: Path) -> tuple[Path, dict[str, np.ndarray]]:
    """The shipped model's graph and the exact arrays the node's backend feeds it."""
    fc = Forecaster.from_checkpoint(default_model_path(), backend="onnx", threads=1)
    if not isinstance(fc.backend, OnnxBackend):
        raise SystemExit("the shipped model did not load in ONNX Runtime")
    batch = node_batch(fc, agents, data, map_dir)
    feed: dict[str, np.ndarray] = {}
    run = fc.backend.session.run

    def capture(names, arrays):  # noqa: ANN001, ANN202 - ONNX Runtime's own signature
        feed.update(arrays)
        return run(names, arrays)

    fc.backend.session.run = capture
    with torch.inference_mode():
        fc.predict(batch)
    fc.close()
    return fc.backend.path, feed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=25)
    ap.add_argument("--data", type=Path, default=DATA / "forecasting")
    ap.add_argument("--map", type=Path, default=DATA / "hd_map")
    args = ap.parse_args()
    torch.set_num_threads(1)
    graph, feed = node_feed(args.agents, args.data, args.map)
    with tempfile.TemporaryDirectory() as tmp:
        plain = Path(tmp) / "no_gemm.onnx"
        n = gemms_as_matmuls(graph, plain)
        paths = {"int8": Path(tmp) / "int8.onnx", "int8-per-channel": Path(tmp) / "int8_pc.onnx",
                 "int8-scorer": Path(tmp) / "int8_scorer.onnx"}
        quantised(plain, paths["int8"], per_channel=False)
        quantised(plain, paths["int8-per-channel"], per_channel=True)
        scorer = matmuls_of(plain, SCORER_WEIGHT)
        if not scorer:
            raise SystemExit(f"no MatMul with the weight {SCORER_WEIGHT} in {graph}: the model changed")
        quantised(plain, paths["int8-scorer"], per_channel=True, nodes=scorer)
        sessions = {"float (the node's)": session(graph),
                    "daz": session(graph, **{"session.set_denormal_as_zero": "1"}),
                    "no-gemm": session(plain),
                    **{name: session(p) for name, p in paths.items()}}
    print(f"{len(feed['agents'])} agents of real Argoverse 1 scenes; {graph.name}; {n} Gemms rewritten; 1 thread")
    ref = next(iter(sessions.values())).run(None, feed)[0]  # [B, H, T, 2]
    moved = {}
    for name, s in sessions.items():
        dist = np.linalg.norm(s.run(None, feed)[0] - ref, axis=-1).max(axis=-1)  # [B, H]
        row = dist.max(axis=1)  # [B] the farthest any mode of the row moved
        moved[name] = (int((row > GOAL_MOVED_M).sum()), float(np.median(row)), float(row.max()))
    times: dict[str, list[float]] = {name: [] for name in sessions}
    for _ in range(3):
        for s in sessions.values():
            s.run(None, feed)
    for _ in range(args.repeats):
        for name, s in sessions.items():
            start = time.perf_counter()
            s.run(None, feed)
            times[name].append((time.perf_counter() - start) * 1e3)
    base = statistics.median(next(iter(times.values())))
    for name, ts in times.items():
        p50 = statistics.median(ts)
        rows, typical, worst = moved[name]
        print(f"{name:20s} p50 {p50:6.1f} ms ({p50 / base:.3f}x)  rows moved > {GOAL_MOVED_M:g} m: {rows:3d} of "
              f"{len(ref)}; a row's farthest mode moved: median {typical:.3g} m, max {worst:.3g} m")


if __name__ == "__main__":
    main()
