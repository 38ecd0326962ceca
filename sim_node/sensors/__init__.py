"""Sensor models of the plant: IMU, magnetometer and delayed motion capture (MODEL.md 6)."""

from .models import SensorSuite

__all__ = ['SensorSuite']
