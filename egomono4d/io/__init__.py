"""egomono4d.io"""
