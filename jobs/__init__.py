"""Job specs (pydantic v2) and the ready-to-run job files beside this module."""
