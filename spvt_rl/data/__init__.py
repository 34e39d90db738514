"""Data: image-state datasets (`dataset`) and the adaptive training-state sets (`adaptive`)."""

from spvt_rl.data.dataset import (
    DatasetError,
    ImageStateDataset,
    dataset_tensors,
    load_dataset,
    train_heldout_split,
)

__all__ = [
    "DatasetError",
    "ImageStateDataset",
    "dataset_tensors",
    "load_dataset",
    "train_heldout_split",
]
