"""Closed-loop evaluation: LIBERO suites and MV-Bench."""

from fourdvla.eval.libero import evaluate_libero
from fourdvla.eval.mvbench import evaluate_mvbench
from fourdvla.eval.runner import EvalSettings

__all__ = ["EvalSettings", "evaluate_libero", "evaluate_mvbench"]
