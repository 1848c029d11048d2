"""nfrtool: Neural Face Rigging (NFR, SIGGRAPH 2023) for face meshes of any triangulation."""
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("nfrtool")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.1.0"
