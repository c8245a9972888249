"""Example data for sarcoscan (synthetic; see README.md) and the script that regenerates it."""
