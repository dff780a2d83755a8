"""egomono4d.model"""
