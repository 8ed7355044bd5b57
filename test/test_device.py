"""--device: resolved and checked up front; CPU everywhere, CUDA wherever torch reports it."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from eqdrive_ros import evaluate as eval_cli
from eqdrive_ros import train as train_cli
from eqdrive_ros.errors import UsageError
from eqdrive_ros.model.checkpoint import load_checkpoint
from eqdrive_ros.training.device import distributed_backend, resolve_device
from train_helpers import TINY, synthetic_fixture

CUDA = torch.cuda.is_available()


synthetic = synthetic_fixture(num_scenes=12, seed=5)


def test_device_specs() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(" CPU ") == torch.device("cpu")
    assert resolve_device("auto") == (torch.device("cuda", 0) if CUDA else torch.device("cpu"))
    assert distributed_backend(torch.device("cpu")) == "gloo"
    assert distributed_backend(torch.device("cuda", 1)) == "nccl"
    for bad in ("gpu", "cuda:x", "cpu:1", "", "cuda:-1"):
        with pytest.raises(UsageError, match="expected auto"):
            resolve_device(bad)
    if CUDA:
        with pytest.raises(UsageError, match="does not exist"):
            resolve_device("cuda:4096")


@pytest.mark.skipif(CUDA, reason="checks the message on a machine without CUDA")
def test_cuda_without_cuda_is_a_clear_usage_error(synthetic: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(UsageError, match="sees no CUDA device here; use --device cpu"):
        resolve_device("cuda")
    common = ["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"), "--out", str(tmp_path / "o"),
              "--no-progress", "--workers", "1"]
    assert train_cli.main(common + ["--device", "cuda"]) == 2
    assert "no CUDA device" in capsys.readouterr().err
    assert train_cli.main(common + ["--amp"]) == 2  # auto = cpu here
    assert "needs a CUDA device" in capsys.readouterr().err
    assert eval_cli.main(["--data", str(synthetic / "scenes"), "--device", "cuda:1", "--no-progress"]) == 2
    assert "no CUDA device" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # failed before any work


@pytest.mark.parametrize("device, amp", [("cpu", False)] + ([("cuda", False), ("cuda", True)] if CUDA else []))
def test_trains_on_the_device_and_the_checkpoint_loads_on_cpu(synthetic: Path, tmp_path: Path, device: str,
                                                              amp: bool) -> None:
    out = tmp_path / f"run-{device}-{amp}"
    args = ["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"), "--out", str(out),
            "--cache-dir", str(tmp_path / "cache"), "--epochs", "1", "--batch-size", "16", "--val-fraction", "0.3",
            "--split", "scene", "--workers", "1", "--threads", "1", "--no-progress", "--device", device,
            *(["--amp"] if amp else []), *TINY]
    assert train_cli.main(args) == 0
    model, extra = load_checkpoint(out / "best.pt")  # map_location cpu
    assert next(model.parameters()).device.type == "cpu"
    assert extra["train_config"]["device"] == device and extra["train_config"]["amp"] == amp
    assert eval_cli.main(["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"), "--model",
                          str(out / "best.pt"), "--device", device, "--no-progress", "--workers", "1"]) == 0
