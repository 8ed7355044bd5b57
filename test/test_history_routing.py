"""Short-history routing: each agent by the model for its history, the batch split, not doubled."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from eqdrive_ros.core.params import check_model, defaults, validate
from eqdrive_ros.core.predictor_core import CoreConfig, PredictorCore, warm_up
from eqdrive_ros.errors import CheckpointError, UsageError
from eqdrive_ros.history_routing import RoutedForecaster, forecaster_from_params, observed_steps
from eqdrive_ros.inference import Forecaster
from eqdrive_ros.model.checkpoint import save_checkpoint
from eqdrive_ros.model.config import EqDriveConfig
from eqdrive_ros.model.eqdrive import EqDrive
from eqdrive_ros.resources import default_model_path, default_short_history_model_path

NS = 1_000_000_000
T0 = 1_700_000_000 * NS
SMALL = dict(hidden=16, channels=16, num_shared_layers=1, map_layers=1, node_hidden=32, prob_hidden=32,
             map_ffn=32, relation_hidden=8)


def _model(seed: int, **changes) -> EqDrive:
    torch.manual_seed(seed)
    return EqDrive(EqDriveConfig(**{**SMALL, **changes}))


class Counting(Forecaster):
    """A torch Forecaster that records the batch sizes it was asked."""

    def __init__(self, model: EqDrive) -> None:
        super().__init__(model)
        self.sizes: list[int] = []

    def predict(self, batch):
        self.sizes.append(len(batch))
        return super().predict(batch)


def _feed(core: PredictorCore, full: int, short: int, short_steps: int = 5) -> int:
    """``full`` cars seen at all 20 steps, ``short`` cars only at the last ``short_steps``."""
    for k in range(20):
        for a in range(full + short):
            if a >= full and k < 20 - short_steps:
                continue
            core.on_track(f"a{a}", T0 + k * NS // 10, 60.0 * a + 1.5 * k, 3.0 * a, "map")
    return T0 + 19 * NS // 10


def test_each_agent_gets_the_model_for_its_history_in_batch_order() -> None:
    main, short = Counting(_model(0)), Counting(_model(1))
    routed = RoutedForecaster(main, short, below_steps=20)
    core = PredictorCore(routed, CoreConfig(max_agents=16))
    t0 = _feed(core, full=4, short=3)
    inp = core.prepare(t0)
    batch = core.builder.build(inp.window, inp.focal, inp.lane_map)
    steps = observed_steps(batch)
    assert sorted(steps.tolist()) == [5, 5, 5, 20, 20, 20, 20]
    fc = routed.predict(batch)
    assert sorted(main.sizes) == [4] and sorted(short.sizes) == [3]  # split, not doubled
    assert routed.last_short == 3 and fc.focal_ids == batch.focal_ids
    is_short = steps < 20
    alone_main = Forecaster(main.model).predict(batch.select(np.flatnonzero(~is_short)))
    alone_short = Forecaster(short.model).predict(batch.select(np.flatnonzero(is_short)))
    np.testing.assert_allclose(fc.traj_centred[~is_short], alone_main.traj_centred, atol=1e-4)
    np.testing.assert_allclose(fc.traj_centred[is_short], alone_short.traj_centred, atol=1e-4)
    np.testing.assert_allclose(fc.probs[~is_short], alone_main.probs, atol=1e-5)
    np.testing.assert_allclose(fc.probs[is_short], alone_short.probs, atol=1e-5)
    assert not np.allclose(Forecaster(main.model).predict(batch.select(np.flatnonzero(is_short))).traj_centred,
                           alone_short.traj_centred, atol=1e-3)  # the two models really differ
    np.testing.assert_array_equal(fc.origin, batch.origin)
    result = core.compute(inp)  # the whole cycle through the routed forecaster
    assert result.kinds == ["model"] * 7 and result.xy.shape == (7, 6, 31, 2)
    assert result.short_history_agents == 3


def test_parallel_routing_answers_the_same() -> None:
    """short_history_parallel: the short rows on a helper thread; the same forecasts."""
    main, short = Forecaster(_model(0)), Forecaster(_model(1))
    serial = RoutedForecaster(main, short, below_steps=20)
    parallel = RoutedForecaster(main, short, below_steps=20, parallel=True)
    batch = _batch(PredictorCore(serial, CoreConfig(max_agents=16)), full=3, short=4)
    a, b = serial.predict(batch), parallel.predict(batch)
    assert parallel.last_short == 4 and parallel._executor is not None
    np.testing.assert_allclose(b.traj_centred, a.traj_centred, atol=1e-5)
    np.testing.assert_allclose(b.probs, a.probs, atol=1e-6)
    parallel.close()
    assert parallel._executor is None
    np.testing.assert_allclose(parallel.predict(batch).traj_centred, a.traj_centred, atol=1e-5)  # restarts
    parallel.close()


def test_parallel_routing_balances_its_calls_over_the_splits_threads() -> None:
    """With the main model split over N threads, the routed batch runs on N threads too
    (not N + 1): the short rows and enough main rows to fill one thread's share on the
    calling thread, the other main rows in equal parts on N - 1 helpers; the same answer."""
    import threading

    main, short = Forecaster(_model(0), split=2), Forecaster(_model(1))
    calls: list[tuple[str, int, str]] = []
    for name, fc in (("main", main), ("short", short)):
        inner = fc.predict_one_call

        def record(batch, name=name, inner=inner):
            calls.append((name, len(batch), threading.current_thread().name))
            return inner(batch)
        fc.predict_one_call = record
    parallel = RoutedForecaster(main, short, below_steps=20, parallel=True)
    serial = RoutedForecaster(Forecaster(_model(0)), Forecaster(_model(1)), below_steps=20)
    batch = _batch(PredictorCore(serial, CoreConfig(max_agents=64)), full=30, short=6)
    assert len(batch) == 36 and parallel.workers == 2
    got, want = parallel.predict(batch), serial.predict(batch)
    here = threading.current_thread().name
    assert sorted((n, k) for n, k, _ in calls) == [("main", 12), ("main", 18), ("short", 6)]
    assert {t for n, k, t in calls if k != 18} == {here}  # the short rows + 12 main rows: 18 on this thread
    assert [t for n, k, t in calls if k == 18][0] != here
    assert got.focal_ids == batch.focal_ids
    np.testing.assert_allclose(got.traj_centred, want.traj_centred, atol=1e-4)
    np.testing.assert_allclose(got.probs, want.probs, atol=1e-5)
    parallel.close()


def test_a_split_forward_answers_the_same() -> None:
    """model_split: a batch as parts on threads; the same forecasts, in the batch's order."""
    from eqdrive_ros.inference import MIN_SPLIT_ROWS

    model = _model(0)
    whole, split = Forecaster(model), Forecaster(model, split=3)
    core = PredictorCore(whole, CoreConfig(max_agents=64))
    batch = _batch(core, full=3 * MIN_SPLIT_ROWS + 2, short=0)
    a, b = whole.predict(batch), split.predict(batch)
    assert split._executor is not None and b.focal_ids == batch.focal_ids
    np.testing.assert_allclose(b.traj_centred, a.traj_centred, atol=1e-4)
    np.testing.assert_allclose(b.probs, a.probs, atol=1e-5)
    split.close()
    small = batch.select(np.arange(MIN_SPLIT_ROWS))  # too small to split: one call, no thread
    split.predict(small)
    assert split._executor is None
    # the smallest batch on all 3 threads (the cycle budget's floor): the routed pair reports its main model's
    assert (split.parallel_rows, whole.parallel_rows) == (3 * MIN_SPLIT_ROWS, 1)
    assert RoutedForecaster(split, whole, below_steps=20).parallel_rows == 3 * MIN_SPLIT_ROWS


def test_the_threshold_decides_and_one_model_alone_takes_one_call() -> None:
    main, short = Counting(_model(0)), Counting(_model(1))
    core = PredictorCore(RoutedForecaster(main, short, below_steps=5), CoreConfig(max_agents=16))
    batch = _batch(core, full=2, short=2)  # the short ones have exactly 5 steps: not below 5
    core.forecaster.predict(batch)
    assert main.sizes == [4] and short.sizes == []
    core.forecaster.below_steps = 6
    core.forecaster.predict(batch.select(np.array([2, 3])))
    assert short.sizes == [2] and main.sizes == [4]


def _batch(core: PredictorCore, full: int, short: int):
    inp = core.prepare(_feed(core, full, short))
    return core.builder.build(inp.window, inp.focal, inp.lane_map)


def test_warm_up_runs_both_models() -> None:
    main, short = Counting(_model(0)), Counting(_model(1))
    routed = RoutedForecaster(main, short, below_steps=3)  # the warm-up's short cars have 2 steps
    warm_up(routed, CoreConfig(), 6)
    assert main.sizes == [3] and short.sizes == [3]
    assert routed.short_total == 3
    routed.reset_counts()
    assert (routed.last_short, routed.short_total) == (0, 0)


def test_bad_thresholds_and_mismatched_models_are_clear_errors() -> None:
    main = Forecaster(_model(0))
    with pytest.raises(UsageError, match="1..20"):
        RoutedForecaster(main, Forecaster(_model(1)), below_steps=21)
    with pytest.raises(UsageError, match="scene inputs"):
        RoutedForecaster(main, Forecaster(_model(1, num_lanes=6)), below_steps=20)
    check_model(validate({"history_steps": 10}), 10, Path("m.pt"))  # routing off: any history length starts


def test_params_choose_the_models(tmp_path: Path) -> None:
    main_path, short_path = tmp_path / "main.pt", tmp_path / "short.pt"
    save_checkpoint(main_path, _model(0), {})
    save_checkpoint(short_path, _model(1), {})
    values = {**defaults(), "backend": "torch", "model_path": str(main_path)}
    fc, path = forecaster_from_params(values)
    assert isinstance(fc, Forecaster) and path == main_path  # a model of one's own: no shipped partner
    fc, _ = forecaster_from_params({**values, "short_history_model_path": str(short_path)})
    assert isinstance(fc, RoutedForecaster) and fc.below_steps == 20 and fc.short_path == short_path
    fc, _ = forecaster_from_params({**values, "short_history_model_path": str(short_path),
                                    "short_history_below_steps": 0})
    assert isinstance(fc, Forecaster)
    with pytest.raises(CheckpointError, match="short-history model .*not found.*short_history_below_steps: 0"):
        forecaster_from_params({**values, "short_history_model_path": str(tmp_path / "missing.pt")})
    with pytest.raises(UsageError, match="1..20"):
        forecaster_from_params({**values, "short_history_model_path": str(short_path),
                                "short_history_below_steps": 30})


def test_a_copy_of_the_shipped_model_pairs_and_a_missing_partner_only_warns(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    import shutil

    from eqdrive_ros import history_routing

    copy = tmp_path / "copy.pt"
    shutil.copyfile(default_model_path(), copy)
    values = {**defaults(), "backend": "torch", "model_path": str(copy)}
    fc, path = forecaster_from_params(values)
    assert isinstance(fc, RoutedForecaster) and path == copy  # the same weights as the shipped model
    monkeypatch.setattr(history_routing, "default_short_history_model_path", lambda: tmp_path / "gone.pt")
    fc, _ = forecaster_from_params(values)
    assert isinstance(fc, Forecaster) and "gone.pt is missing" in caplog.text


def test_the_shipped_models_pair_by_default() -> None:
    assert default_short_history_model_path().is_file(), "models/eqdrive_av1_short.pt is shipped"
    fc, path = forecaster_from_params({**defaults(), "backend": "torch"})
    assert path == default_model_path()
    assert isinstance(fc, RoutedForecaster) and fc.below_steps == fc.model.cfg.t_in == 20 and fc.parallel
    main_cfg, short_cfg = fc.main.model.cfg, fc.short.model.cfg
    # the short-history model answers with the shipped model's selection settings
    from eqdrive_ros.model.config import INFERENCE_KEYS

    for key in INFERENCE_KEYS:
        assert getattr(short_cfg, key) == getattr(main_cfg, key), key
