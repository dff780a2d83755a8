"""The distributed runtime of egomono4d: job specs → Ray stages → committed Parquet outputs.

Stages are thin adapters over the `egomono4d` library; no geometry or model code lives here.
"""
