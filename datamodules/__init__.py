"""LightningDataModules of nrio: windows of prepared sequences for training and validation."""

from datamodules.windows import WindowDataModule, WindowDataset, collate_windows

__all__ = ["WindowDataModule", "WindowDataset", "collate_windows"]
