"""llpl: life-long policy learning for path-tracking control (Gong et al.)."""

__version__ = "0.1.0"
