"""The paper's studies, and a face that aged, as named, reproducible experiments (``hydrapos experiment NAME``)."""

from hydrapos.experiments.paper import EXPERIMENTS, run_experiment

__all__ = ["EXPERIMENTS", "run_experiment"]
