"""Runnable studies built on fjsac_jax and tuning (reproduction, calibration, sweeps, benchmarks)."""
