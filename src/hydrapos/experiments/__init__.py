"""The paper's studies as named, reproducible experiments (``hydrapos experiment NAME``)."""

from hydrapos.experiments.paper import EXPERIMENTS, run_experiment

__all__ = ["EXPERIMENTS", "run_experiment"]
