"""Depth camera sources behind one interface."""
