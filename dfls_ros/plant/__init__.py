"""Physical DFLS plant (no ROS): two-stroke MVEM + ducted fan, paper section 2.

Entry points: :class:`DFLSPlant` (``step``, ``reset``, ``steady_state``), :class:`PlantOutput`,
:func:`load_plant_params`, :class:`DuctedFan`.
"""

from dfls_ros.plant.dfls import DFLSPlant, PlantOutput
from dfls_ros.plant.fan import DuctedFan
from dfls_ros.plant.params import PlantParams, load_plant_params

__all__ = ["DFLSPlant", "DuctedFan", "PlantOutput", "PlantParams", "load_plant_params"]
