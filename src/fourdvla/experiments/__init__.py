"""The paper's experiments at the scale of one machine: coordinate-system chaos
(``experiments.chaos``) and MV-Bench in-view / cross-view (``experiments.mvbench``)."""

from fourdvla.experiments import chaos, mvbench
from fourdvla.experiments.chaos import ChaosProtocol, run_chaos
from fourdvla.experiments.mvbench import MVBenchProtocol, run_mvbench

__all__ = ["ChaosProtocol", "MVBenchProtocol", "chaos", "mvbench", "run_chaos", "run_mvbench"]
