"""egomono4d.correspondence"""
