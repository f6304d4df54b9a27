"""usvs: visual servoing on 2-D ultrasound images."""
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("usvs")
except PackageNotFoundError:  # not installed (a source tree on sys.path)
    __version__ = "0+unknown"
