"""What the tests run on: the registry's shipped bundles (``models/registry.toml``) and fixtures
built from them or from scratch, never files of the results store (``results/``), which holds
history and may be pruned or regenerated."""

from __future__ import annotations

import atexit
import functools
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models"
_TMP = Path(tempfile.mkdtemp(prefix="superball-tests-"))  # fixtures written once per session
_OWNER = os.getpid()
atexit.register(lambda: os.getpid() == _OWNER and shutil.rmtree(_TMP, ignore_errors=True))


def bundle(name: str) -> Path:
    """A registry bundle's folder (the name must be in the registry)."""
    from onboard.registry import load_registry

    if name not in load_registry(MODELS / "registry.toml"):
        raise KeyError(f"{name} is not in models/registry.toml")
    return MODELS / name


def load_registry_names() -> list[str]:
    from onboard.registry import load_registry

    return list(load_registry(MODELS / "registry.toml"))


def policy(name: str = "gps-sync-flat-normal") -> Path:
    """A registry bundle's policy ONNX (the default: the P2 network, one network of layout 1)."""
    return bundle(name) / "policy.onnx"


@functools.cache
def quickstep_shape() -> np.ndarray:
    """The shipped QuickStep shape (24 reduced rest lengths, b): the constant output of the
    ``quickstep-flat-normal`` bundle's policy."""
    from onboard.bundle import run_onnx

    blob = policy("quickstep-flat-normal").read_bytes()
    return np.asarray(run_onnx(blob, np.zeros((1, 45), np.float32))[0], dtype=float)


@functools.cache
def quickstep_json(steered: bool = False) -> str:
    """A QuickStep JSON of the shipped shape (``toolchain quickstep``'s format), with Eq. 10's
    frames or (``steered``) the bundle's frame rule; the path, as a string."""
    manifest = json.loads((bundle("quickstep-flat-normal") / "manifest.json").read_text())
    doc: dict[str, object] = {
        "u_bar_b": quickstep_shape().tolist(), "system": "normal", "terrain": "flat"
    }  # fmt: skip
    if steered:
        doc["selection"] = manifest["selection"]
    path = _TMP / ("quickstep-steered.json" if steered else "quickstep.json")
    path.write_text(json.dumps(doc))
    return str(path)


@functools.cache
def layout_policy(layout: int, seed: int = 0) -> str:
    """An untrained policy network of observation layout ``layout`` (2: + support tilt, 3: +
    the bottom3 state), exported as training exports it; the path, as a string."""
    import torch

    from onboard.robot.layout import OBS_DIMS
    from toolchain.gps.policy_net import PolicyNet, export_onnx

    torch.manual_seed(seed)
    path = _TMP / f"layout{layout}-{seed}.onnx"
    path.write_bytes(export_onnx(PolicyNet(OBS_DIMS[layout])))
    return str(path)
