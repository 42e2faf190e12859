"""Baseline controllers: pure pursuit, Stanley, linear MPC, and the offline-to-online actor-critic."""
