"""Figures of scenes and forecasts (matplotlib, headless)."""
