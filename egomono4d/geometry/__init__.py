"""egomono4d.geometry"""
