"""Modelica -> CasADi: the plant's dynamics as symbolic expressions (see `plant.py`)."""
from .modelica_import import MODELICA_DIR, ModelicaError
from .plant import ParameterRangeError, Plant, Variable, load_plant

__all__ = ["MODELICA_DIR", "ModelicaError", "ParameterRangeError", "Plant", "Variable", "load_plant"]
