"""Learned models of GEM-SMPC: prediction model f̂, WAE uncertainty model, Gaussian residual
model, their normalisation, files and evaluation (see docs/models.md)."""

from gemsmpc.models.bundle import Models, OcpNetworks
from gemsmpc.models.gaussian import GaussianParameters, GaussianResidualModel
from gemsmpc.models.io import FORMAT_VERSION, ModelFileError, load_models, models_hash, save_models
from gemsmpc.models.networks import MlpSpec
from gemsmpc.models.normalisation import Normalisation
from gemsmpc.models.prediction import PredictionConfig, PredictionModel
from gemsmpc.models.training import TrainConfig, train_models, usable_mask
from gemsmpc.models.wae import WaeConfig, WaeModel

__all__ = [
    "FORMAT_VERSION",
    "GaussianParameters",
    "GaussianResidualModel",
    "MlpSpec",
    "ModelFileError",
    "Models",
    "Normalisation",
    "OcpNetworks",
    "PredictionConfig",
    "PredictionModel",
    "TrainConfig",
    "WaeConfig",
    "WaeModel",
    "load_models",
    "models_hash",
    "save_models",
    "train_models",
    "usable_mask",
]
