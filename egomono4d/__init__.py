"""EgoMono4D as a library: geometry, model, correspondence, metrics, synthetic scenes, readers.

Importable without Ray. Conventions (frames, units, intrinsics forms, flow direction) are in
docs/conventions.md and in each function's docstring.
"""

__version__ = "0.1.0"
