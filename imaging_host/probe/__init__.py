"""Ultrasound probe sources (OpenIGTLink)."""
