"""Dynamics models (docs/paper-and-code.md §3): the batched multi-headed ensemble, its context encoder, its config."""

from .config import ModelConfig
from .dynamics import ContextEncoder, DynamicsEnsemble, MultiHeadedEnsemble
from .ensemble import EnsembleLinear, EnsembleMLP
from .interface import DynamicsModel
from .normalizer import Normalizer
from .true_dynamics import TrueDynamics

__all__ = [
    "ContextEncoder",
    "DynamicsEnsemble",
    "DynamicsModel",
    "EnsembleLinear",
    "EnsembleMLP",
    "ModelConfig",
    "MultiHeadedEnsemble",
    "Normalizer",
    "TrueDynamics",
]
