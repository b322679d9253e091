"""implementd: a steering controller that puts the implement, not the rear axle, on the line."""

__version__ = "0.1.0"
