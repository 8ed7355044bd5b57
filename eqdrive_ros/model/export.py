"""Export the focal inference of a goal-decoder EqDrive to ONNX.

What is exported is :meth:`EqDrive.forward_focal`: steps 1-6 without the per-mode heads
(they only predict the neighbour slots), the goal decoder's proposal scoring, the goal
selection (its loops have fixed trip counts: H modes, ``goal_select_refine`` rounds) and
the completion -- scenes in, the focal agents' H trajectories and probabilities out. One
ONNX Runtime call then runs a whole forward without the Python interpreter between
operators, so the node's input callbacks do not slow it down (torch's many small
operators each take the GIL back). The graph has one dynamic axis, the batch B; agents,
lanes and lane points are the model's sizes (the SceneBuilder pads to them); every
inference setting is baked in (the cache key, :func:`graph_key`, covers the config).

The export is ``torch.onnx.export(dynamo=True)`` (torch.export: a data-dependent Python
branch fails the export instead of being silently baked in; ``EqDrive.branch_free``
removes the one the forward has). Needs the ``onnx`` and ``onnxscript`` packages.
"""

from __future__ import annotations

import hashlib
import importlib.util
import logging
import os
import tempfile
from pathlib import Path

import torch
from torch import Tensor, nn

from .eqdrive import EqDrive

LOG = logging.getLogger(__name__)

INPUT_NAMES = ("agents", "agent_mask", "lanes", "lane_mask")
OUTPUT_NAMES = ("traj", "probs")  # [B, H, T_out, 2] metres (input frame), [B, H]
OPSET = 18
GRAPH_FORMAT = 2  # what the graph computes (1: proposals only; 2: the whole focal inference); in the cache key
EXAMPLE_BATCH = 8  # scenes in the example input of the export (B is dynamic)


class ExportError(RuntimeError):
    """The model cannot be exported (no goal decoder, or the ONNX tooling is missing)."""


class FocalForecastGraph(nn.Module):
    """:meth:`EqDrive.forward_focal` as the module ONNX exports."""

    def __init__(self, model: EqDrive) -> None:
        super().__init__()
        self.model = model

    def forward(self, agents: Tensor, agent_mask: Tensor, lanes: Tensor, lane_mask: Tensor) -> tuple[Tensor, Tensor]:
        return self.model.forward_focal(agents, agent_mask, lanes, lane_mask)


def example_inputs(model: EqDrive, batch: int = EXAMPLE_BATCH) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """A small valid input of the model's sizes: agents driving straight along lanes
    (every lane slot valid except the last, every step observed except one)."""
    cfg = model.cfg
    A, T, L, K = cfg.num_agents, cfg.t_in, cfg.num_lanes, cfg.lane_points
    g = torch.Generator().manual_seed(0)
    steps = torch.arange(T, dtype=torch.float32) - (T - 1)  # [T], 0 at t0
    lateral = torch.arange(A, dtype=torch.float32) * 3.5  # [A]
    speed = 5.0 + 10.0 * torch.rand(batch, A, 1, generator=g)  # [B, A, 1] m/s
    x = speed * steps * 0.1 + 8.0 * torch.arange(A)[None, :, None]  # [B, A, T]
    y = lateral[None, :, None].expand(batch, A, T)
    agents = torch.stack([x, y], dim=-1) - torch.stack([x[:, :1, -1:], y[:, :1, -1:]], dim=-1)
    agent_mask = torch.ones(batch, A, T, dtype=torch.bool)
    agent_mask[:, -1, 0] = False
    s = torch.linspace(-20.0, 79.0, K)  # [K]
    lanes = torch.stack([s.expand(batch, L, K), (torch.arange(L, dtype=torch.float32) * 3.5)[None, :, None]
                         .expand(batch, L, K)], dim=-1)  # [B, L, K, 2]
    lane_mask = torch.ones(batch, L, dtype=torch.bool)
    lane_mask[:, -1] = False
    return agents, agent_mask, lanes, lane_mask


def graph_key(model: EqDrive) -> str:
    """A hex digest of what the exported graph depends on: the graph format, the model
    code (every module of this package: a changed selection must not reuse a graph of the
    old one from the cache), weights, config, torch version."""
    h = hashlib.sha256()
    h.update(f"format {GRAPH_FORMAT} opset {OPSET}".encode())
    for source in sorted(Path(__file__).parent.glob("*.py")):  # the code that computes the graph
        h.update(source.name.encode())
        h.update(source.read_bytes())
    h.update(repr(model.cfg).encode())
    h.update(torch.__version__.encode())
    for name, tensor in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def export_onnx(model: EqDrive, path: Path) -> Path:
    """Write ``model``'s focal-inference graph to ``path`` (atomically). Returns ``path``."""
    if model.goal_decoder is None:
        raise ExportError("only goal-decoder models export to ONNX (EqDriveConfig.goal_decoder)")
    missing = [name for name in ("onnx", "onnxscript") if importlib.util.find_spec(name) is None]
    if missing:
        raise ExportError(f"the ONNX export needs the {' and '.join(missing)} package(s); "
                          "install the project's requirements.txt")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    was_training, was_branch_free = model.training, model.branch_free
    model.eval()
    model.branch_free = True
    batch = torch.export.Dim.DYNAMIC
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".onnx.part")
    os.close(fd)
    try:
        with torch.no_grad():
            program = torch.onnx.export(FocalForecastGraph(model), example_inputs(model), dynamo=True,
                                        opset_version=OPSET, input_names=list(INPUT_NAMES),
                                        output_names=list(OUTPUT_NAMES), dynamic_shapes=({0: batch},) * 4,
                                        verbose=False)
        program.save(tmp, external_data=False)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; the cache may be shared
        os.replace(tmp, path)
    finally:
        model.train(was_training)
        model.branch_free = was_branch_free
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path
