"""Forecasting metrics (argoverse-api conventions)."""

from eqdrive_ros.metrics.forecasting import MetricConfig, forecast_errors, summarize

__all__ = ["MetricConfig", "forecast_errors", "summarize"]
