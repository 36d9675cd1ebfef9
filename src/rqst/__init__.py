"""rqst: learning human objectives by evaluating hypothetical behaviour.

`rqst.load_run(RUN_DIR)` loads a finished run and its reward model (`rqst.api`); it is
imported on first use, so `import rqst` imports neither JAX nor a domain.
"""

from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING, Any

try:
    __version__ = version("rqst")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"

if TYPE_CHECKING:
    from rqst.api import load_run

__all__ = ["__version__", "load_run"]


def __getattr__(name: str) -> Any:
    if name == "load_run":
        from rqst.api import load_run

        return load_run
    raise AttributeError(f"module 'rqst' has no attribute {name!r}")
