"""Imaging host: camera and probe sources, surface extraction, arc fitting, thickness, scan record."""
