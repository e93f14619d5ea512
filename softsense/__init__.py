"""softsense: 3D proprioception for pneumatic soft robots from in-chamber LED/LDR sensors.

Data flows one way through the subpackages::

    assets/ -> sim -> optics -> capture -> shape -> learn -> runtime

``capture`` and ``shape`` are leaves (they import no other subpackage). Units are SI
inside (m, Pa, s, N, W); millimetres and degrees appear only at file boundaries and in
reports.
"""

from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("softsense")
except _metadata.PackageNotFoundError:  # running from a source tree without install
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
