"""credloc: visual localization with calibrated uncertainty."""

__version__ = "0.1.0"
