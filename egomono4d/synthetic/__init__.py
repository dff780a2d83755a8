"""egomono4d.synthetic"""
