"""The base of koopgait: the skeleton, the records passed between stages, the strict config, the errors,
recording and artifact io, and the output folders. It imports nothing else of koopgait; perception,
fusion, learning and everything in pipeline build on it."""
