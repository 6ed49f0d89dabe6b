"""Dataset loaders for the real on-disk formats, and the synthetic world (``data.synth``)."""

from dsdtool.data.base import DATASETS, Dataset, Sample, open_dataset, register

__all__ = ["DATASETS", "Dataset", "Sample", "open_dataset", "register"]
