"""Offline training CLI: rollouts, GPS-SyNC, evaluation, kNN classifier, ONNX export. Needs the
package's ``sim`` and ``toolchain`` extras (``onboard.extras``: without them, a clear line)."""

from onboard.extras import require

require(
    "sim", "toolchain", what="the training toolchain (superball-toolchain, python -m toolchain)"
)
