"""Offline training CLI: rollouts, GPS-SyNC, evaluation, kNN classifier, ONNX export."""
