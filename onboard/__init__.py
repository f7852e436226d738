"""SUPERball onboard core: shared robot model (``onboard.robot``) and the 10 Hz service.

Dependency-light by design: importing this package needs only numpy (the service adds
onnxruntime, python-can, pyserial and cantools). It must never import torch, dartpy or sklearn.
"""

__version__ = "0.1.0"
