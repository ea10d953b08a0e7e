"""fourdvla: 4D-VLA, spatiotemporal vision-language-action policies with cross-scene calibration."""

__version__ = "0.1.0"
