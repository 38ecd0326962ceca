"""The 10 kHz MuJoCo plant of the 12 g flapping-wing robot (pure code, no ROS import)."""

from .config import load_plant_config, PlantConfig
from .simulator import Plant, PlantInputError, SimulationDiverged, TickResult, warm_up

__all__ = ['load_plant_config', 'Plant', 'PlantConfig', 'PlantInputError',
           'SimulationDiverged', 'TickResult', 'warm_up']
