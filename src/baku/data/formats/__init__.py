"""Importers and exporters between baku datasets and other formats (LIBERO/robomimic HDF5, LeRobot)."""
