"""The 4D-VLA model: configuration, processor and network."""

from fourdvla.model.configuration import BACKBONES, DataNeeds, FourDVLAConfig
from fourdvla.model.heads import action_loss
from fourdvla.model.modeling import FourDVLA, FourDVLAOutput
from fourdvla.model.processor import FourDVLAInputs, FourDVLAProcessor, Sample, ViewInputs, collate

__all__ = [
    "BACKBONES",
    "DataNeeds",
    "FourDVLA",
    "FourDVLAConfig",
    "FourDVLAInputs",
    "FourDVLAOutput",
    "FourDVLAProcessor",
    "Sample",
    "ViewInputs",
    "action_loss",
    "collate",
]
