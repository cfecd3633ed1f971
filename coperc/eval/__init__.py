"""Metrics, tables, plots and pictures."""
