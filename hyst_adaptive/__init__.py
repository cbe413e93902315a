"""hyst_adaptive: adaptive failure compensation of hysteretic actuators (strict-feedback plants)."""
__version__ = "0.1.0"
