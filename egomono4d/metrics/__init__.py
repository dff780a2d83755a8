"""egomono4d.metrics"""
