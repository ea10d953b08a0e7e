"""The paper's experiments at the scale of one machine, each one module registered by name
(``experiments.registry``): coordinate-system chaos (``chaos``), MV-Bench in-view / cross-view
(``mvbench``), history and the ablation arms (``history``), cross-scene pretraining then
fine-tuning (``pretrain``); what they share (``common``, ``results``)."""

from fourdvla.experiments import chaos, history, mvbench, pretrain_report, registry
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
    "registry",
    "run_chaos",
    "run_history",
    "run_mvbench",
    "run_pretrain",
]
