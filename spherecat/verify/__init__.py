"""Checking the chain against the truth: model checks, validation, thresholds, regression, hooks, suites, sweeps."""
