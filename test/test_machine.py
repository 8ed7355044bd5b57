"""The machine description a cross-validation fold records (training/machine.py)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest

from eqdrive_ros.training.machine import cpu_model, machine_facts, machine_label


def test_cpu_model_reads_cpuinfo_and_falls_back(tmp_path: Path) -> None:
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 9B14\nflags\t: fpu\n")
    assert cpu_model(info) == "AMD EPYC 9B14"
    arm = tmp_path / "arm"
    arm.write_text("processor\t: 0\nBogoMIPS\t: 50.00\nModel\t: Raspberry Pi 5\n")
    assert cpu_model(arm) == "Raspberry Pi 5"
    assert cpu_model(tmp_path / "missing")  # the platform's answer, never empty


def test_machine_facts_are_json_and_labelled() -> None:
    facts = json.loads(json.dumps(machine_facts()))
    assert facts["logical_cpus"] >= 1 and facts["torch"] and facts["numpy"]
    assert isinstance(facts["simd"], list)
    label = machine_label(facts)
    assert facts["cpu"] in label and str(facts["torch_cpu_capability"]) in label
    assert machine_label({"cpu": "X", "torch_cpu_capability": "AVX2", "simd": ["AVX", "AVX2"]}) == "X (AVX2; AVX2)"
    assert machine_label({"cpu": "Y", "simd": []}) == "Y (?; no SIMD)"
    assert machine_label({"cpu": "X", "torch_cpu_capability": "AVX2", "simd": ["AVX2"], "torch": "2.13.0+cpu"}) \
        == "X (AVX2; AVX2; torch 2.13.0+cpu)"


def test_eval_warns_when_runs_trained_on_different_machines(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                            caplog: pytest.LogCaptureFixture) -> None:
    from eqdrive_ros import evaluate

    runs = []
    for name, cpu in (("a", "CPU A"), ("b", "CPU B"), ("c", "CPU A")):
        run = tmp_path / name
        (run / "fold0").mkdir(parents=True)
        (run / "cv.json").write_text(json.dumps({"folds": 1}))
        (run / "fold0" / "fold.json").write_text(json.dumps({"fold": 0, "machine": {"cpu": cpu, "simd": ["AVX2"]}}))
        runs.append(run)
    with caplog.at_level(logging.INFO, logger="eqdrive_ros.evaluate"):
        evaluate._report_machines([runs[0], runs[2]])
    assert "different machines" not in caplog.text and "CPU A" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="eqdrive_ros.evaluate"):
        evaluate._report_machines(runs[:2])
    assert "different machines" in caplog.text and "CPU B" in caplog.text
    (runs[1] / "fold0" / "fold.json").write_text(json.dumps({"fold": 0}))  # trained before machines were recorded
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="eqdrive_ros.evaluate"):
        evaluate._report_machines(runs[:2])
    assert "different machines" not in caplog.text and "unknown" in caplog.text


def test_eval_compares_machines_fold_by_fold(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """The same two machines in both runs, but not for the same folds; an unknown fold is
    left out of the comparison, not the whole run."""
    from eqdrive_ros import evaluate

    def run(name: str, cpus: tuple[str | None, ...]) -> Path:
        out = tmp_path / name
        out.mkdir()
        (out / "cv.json").write_text(json.dumps({"folds": len(cpus)}))
        for k, cpu in enumerate(cpus):
            (out / f"fold{k}").mkdir()
            record = {"fold": k, **({"machine": {"cpu": cpu, "simd": ["AVX2"]}} if cpu else {})}
            (out / f"fold{k}" / "fold.json").write_text(json.dumps(record))
        return out

    ab, ba, a_unknown, aa = run("ab", ("CPU A", "CPU B")), run("ba", ("CPU B", "CPU A")), \
        run("a_", ("CPU A", None)), run("aa", ("CPU A", "CPU A"))
    with caplog.at_level(logging.INFO, logger="eqdrive_ros.evaluate"):
        evaluate._report_machines([ab, ba])
    assert "folds 0, 1 of the runs trained on different machines" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="eqdrive_ros.evaluate"):
        evaluate._report_machines([ba, a_unknown])
    assert "fold 0 of the runs trained on different machines (fold 0: CPU A (?; AVX2) vs CPU B (?; AVX2))" \
        in caplog.text
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="eqdrive_ros.evaluate"):
        evaluate._report_machines([aa, a_unknown])
    assert "different machines" not in caplog.text
