"""Training: named recipes and the accelerate-based loop."""

from fourdvla.train.recipes import RECIPES, Recipe, get_recipe
from fourdvla.train.trainer import train

__all__ = ["RECIPES", "Recipe", "get_recipe", "train"]
