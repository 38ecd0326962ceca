"""Plant side of flapping_flight: the MuJoCo simulator, sensor models and the hardware link."""
