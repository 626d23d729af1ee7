"""The outputs stage and what it computes from a skeleton: clinical outcomes, exports (CSV, TRC, C3D), the
report, the paper's evaluation metrics, and the recording summary of `koopgait inspect`. Imports only the
base (pipeline.core)."""
