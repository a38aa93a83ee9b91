"""NoMaD visual navigation model, DDPM, MPPI and the navigation loop (library; stages live elsewhere)."""

from __future__ import annotations

from pipeline.vnm.dataset import DatasetConfig, NomadDataset, Trajectory, load_gnm_dataset
from pipeline.vnm.diffusion import DDPMScheduler, naction_to_waypoints, waypoints_to_naction
from pipeline.vnm.errors import CheckpointError, DatasetError, InputShapeError, VnmConfigError, VnmError
from pipeline.vnm.model import (
    NoMaD,
    NomadConfig,
    build_model,
    build_model_seeded,
    load_checkpoint,
    save_checkpoint,
)
from pipeline.vnm.mppi import MPPI, MPPIConfig
from pipeline.vnm.navigate import Navigator, NavigatorConfig, NavStep
from pipeline.vnm.train import TrainConfig, TrainStep, evaluate_loss, train

__all__ = [
    "MPPI",
    "CheckpointError",
    "DDPMScheduler",
    "DatasetConfig",
    "DatasetError",
    "InputShapeError",
    "MPPIConfig",
    "NavStep",
    "Navigator",
    "NavigatorConfig",
    "NoMaD",
    "NomadConfig",
    "NomadDataset",
    "TrainConfig",
    "TrainStep",
    "Trajectory",
    "VnmConfigError",
    "VnmError",
    "build_model",
    "build_model_seeded",
    "evaluate_loss",
    "load_checkpoint",
    "load_gnm_dataset",
    "naction_to_waypoints",
    "save_checkpoint",
    "train",
    "waypoints_to_naction",
]
