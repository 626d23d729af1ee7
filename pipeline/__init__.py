"""koopgait: lower-body tracking for clinical mobility assessment.

`pipeline` holds the base modules (records, skeleton, config, errors), recording io, the simulator,
the stage runner and the command line.
"""

__version__ = "0.2.0"
