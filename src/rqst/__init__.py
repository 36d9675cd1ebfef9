"""rqst: learning human objectives by evaluating hypothetical behaviour."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("rqst")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"
