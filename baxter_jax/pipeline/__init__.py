"""Experiment configs (TOML), the staged runner, report.md and figures."""
