"""SUPERball onboard core: shared robot model (``onboard.robot``) and the 10 Hz service.

Dependency-light by design: importing this package needs only numpy (the service adds
onnxruntime, python-can, pyserial and cantools). It must never import torch, dartpy or sklearn.
"""

from importlib.metadata import PackageNotFoundError, version

try:  # the installed distribution's: a git tag's (setuptools-scm, CHANGELOG.md)
    __version__ = version("superball")
except PackageNotFoundError:  # run from a copy of the files, not installed
    __version__ = "unknown"
