"""koopgait: lower-body tracking for clinical mobility assessment.

`pipeline` by role: `core/` the base (records, skeleton, config, errors, recording and artifact io, output
folders; it imports nothing else of koopgait), `simulator/` the simulated recordings, `outputs/` the
outputs stage (clinical outcomes, exports, report, evaluation), and at this level the orchestration: the
stage runner (`run`), `batch`, `compare`, `bench` and the command line (`cli`).
"""

__version__ = "0.2.0"
