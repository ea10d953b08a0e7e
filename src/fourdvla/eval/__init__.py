"""Closed-loop evaluation: LIBERO suites and MV-Bench."""

from fourdvla.eval.libero import evaluate_libero, evaluate_mvbench

__all__ = ["evaluate_libero", "evaluate_mvbench"]
