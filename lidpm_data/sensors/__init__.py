"""Lidar sensors: the beam-pattern spec and registry (``spec``, re-exported here), ray casting against meshes
(``raycast``) and resimulating a cloud as another sensor (``resample``)."""

from .spec import ALIASES, SENSORS, Sensor, get_sensor, load_sensor_file, sensor_names

__all__ = ["ALIASES", "SENSORS", "Sensor", "get_sensor", "load_sensor_file", "sensor_names"]
