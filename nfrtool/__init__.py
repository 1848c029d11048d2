"""nfrtool: Neural Face Rigging (NFR, SIGGRAPH 2023) for face meshes of any triangulation.

The public API, flat (loaded on first use, so ``import nfrtool`` stays light)::

    import nfrtool
    mesh = nfrtool.read_mesh("head.obj")
    std, report = nfrtool.standardize_mesh(mesh)
    nfrtool.retarget(["smile.obj"], "target.obj", "out/", source_neutral="neutral.obj")

The packages are the layers (ARCHITECTURE.md): core, geometry, exchange, faces, standardize,
rigfit, nn, backends, jobs, cli.
"""
from importlib import import_module
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("nfrtool")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.1.0"

#: public name -> the module that defines it
_PUBLIC = {
    "NfrError": "nfrtool.core.errors",
    "MeshError": "nfrtool.core.errors",
    "UsageError": "nfrtool.core.errors",
    "MissingComponentError": "nfrtool.core.errors",
    "Mesh": "nfrtool.exchange.mesh",
    "read_mesh": "nfrtool.exchange.mesh",
    "write_mesh": "nfrtool.exchange.mesh",
    "read_weights": "nfrtool.exchange.weights",
    "write_weights": "nfrtool.exchange.weights",
    "read_livelink": "nfrtool.exchange.weights",
    "write_rig_file": "nfrtool.exchange.rigfile",
    "standardize_mesh": "nfrtool.standardize.pipeline",
    "standardize_sequence": "nfrtool.standardize.pipeline",
    "StandardizeReport": "nfrtool.standardize.report",
    "CanonicalFrame": "nfrtool.standardize.frame",
    "make_backend": "nfrtool.backends",
    "retarget": "nfrtool.jobs.retarget",
    "retarget_arrays": "nfrtool.jobs.retarget",
    "encode": "nfrtool.jobs.retarget",
    "blendshapes": "nfrtool.jobs.retarget",
}

__all__ = ["__version__", *_PUBLIC]


def __getattr__(name: str):
    if name in _PUBLIC:
        value = getattr(import_module(_PUBLIC[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'nfrtool' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
