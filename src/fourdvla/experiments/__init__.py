"""The paper's experiments at the scale of one machine: coordinate-system chaos
(``experiments.chaos``), MV-Bench in-view / cross-view (``experiments.mvbench``), and history and
the ablation arms (``experiments.history``)."""

from fourdvla.experiments import chaos, history, mvbench, pretrain_report
from fourdvla.experiments.chaos import ChaosProtocol, run_chaos
from fourdvla.experiments.history import HistoryProtocol, run_history
from fourdvla.experiments.mvbench import MVBenchProtocol, run_mvbench
from fourdvla.experiments.pretrain import PretrainProtocol, run_pretrain

__all__ = [
    "ChaosProtocol",
    "HistoryProtocol",
    "MVBenchProtocol",
    "PretrainProtocol",
    "chaos",
    "history",
    "mvbench",
    "pretrain_report",
    "run_chaos",
    "run_history",
    "run_mvbench",
    "run_pretrain",
]
