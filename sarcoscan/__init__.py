"""sarcoscan: the command line, the demo launcher, the viewer bridge, report and replay."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("sarcoscan")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+source"
