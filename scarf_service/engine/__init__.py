"""The mapping engine: posed frames in, scale-consistent submaps and a global map out.

Pure computation over numpy/torch arrays: no HTTP, no Redis, no paths.
"""
