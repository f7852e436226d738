"""Policy/classifier bundles: a directory with ``manifest.json``, ``policy.onnx`` and
``classifier.onnx`` (format in ``docs/bundle.md``). ``load_bundle`` verifies everything before the
service may use it and refuses, with a message that says what is wrong, a bundle that is missing a
file, has a file whose sha256 differs from the manifest, names a file outside its directory, or
was made for another format, layout, feature version or (given the robot's) bar length.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from onboard.constants import REST_MAX_B, REST_MIN_B
from onboard.errors import BundleError
from onboard.features import FEATURES_VERSION, N_FEATURES
from onboard.robot.layout import ACT_DIM, LAYOUT_VERSION, OBS_DIM, layout_of
from onboard.robot.selection import SelectionRule
from onboard.robot.stall import StallRule

BUNDLE_FORMAT = "superball-bundle"
BUNDLE_FORMAT_VERSION = 1
MANIFEST = "manifest.json"
MAX_MANIFEST_BYTES = 1 << 20
BAR_LENGTH_TOLERANCE_M = 1e-3  # a bundle for another bar length than the robot's is refused
_FILE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}")
_SHA256 = re.compile(r"[0-9a-f]{64}")


MODELS_ENV = "SUPERBALL_MODELS"  # an explicit folder of bundles, searched before the shipped ones


def shipped_models_dirs() -> list[Path]:
    """Where a bundle named by its name alone is looked for, in order: ``$SUPERBALL_MODELS``, the
    bundles installed with the package (``onboard/models/`` in a wheel) and a checkout's
    ``models/`` (docs/bundle.md, "Finding a bundle")."""
    import os

    here = Path(__file__).resolve().parent
    dirs = [Path(os.environ[MODELS_ENV])] if os.environ.get(MODELS_ENV) else []
    return dirs + [here / "models", here.parent / "models"]


def resolve_bundle(path: str | Path) -> Path:
    """The bundle directory ``path`` names: itself if it is a directory; else, for a bare name
    or ``models/NAME``, the first ``shipped_models_dirs()`` entry holding NAME; else ``path``
    unchanged (``load_bundle`` then says it does not exist and where it looked)."""
    p = Path(path)
    if (
        p.is_dir()
        or p.is_absolute()
        or len(p.parts) > 2
        or (len(p.parts) == 2 and p.parts[0] != "models")
    ):
        return p
    for d in shipped_models_dirs():
        if (d / p.name / MANIFEST).is_file():
            return d / p.name
    return p


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass(frozen=True)
class Manifest:
    """The typed view of a ``manifest.json`` (``docs/bundle.md``): ``parse`` reads and checks a
    document, ``to_json`` writes one (``onboard.bundle_writer.write_bundle``); the whole
    document, with its free-form reports, stays in ``Bundle.manifest``."""

    bar_length_m: float
    rest_bounds_b: tuple[float, float] = (REST_MIN_B, REST_MAX_B)
    controller: str = ""
    system: str = ""  # what it was trained on ("training")
    terrain: str = ""
    selection: SelectionRule = field(default_factory=SelectionRule)  # (absent: Eq. 10)
    stall: StallRule | None = None  # (absent: none, the paper's controller)
    policy_file: str = "policy.onnx"
    classifier_file: str = "classifier.onnx"

    def to_json(self, sha256: dict[str, str], **reports: Any) -> dict[str, Any]:
        """The manifest document: the format's versions, this view, the free-form ``reports``
        (``evaluation``, ``classifier_report``, ``created``, ``command``, ``provenance``) and
        the files with their ``sha256`` by role (``policy``, ``classifier``). ``parse`` of it
        gives this view back."""
        doc: dict[str, Any] = {
            "format": BUNDLE_FORMAT,
            "format_version": BUNDLE_FORMAT_VERSION,
            "layout_version": LAYOUT_VERSION,
            "features_version": FEATURES_VERSION,
            "bar_length_m": self.bar_length_m,
            "rest_bounds_b": list(self.rest_bounds_b),
            "controller": self.controller,
            "training": {"system": self.system, "terrain": self.terrain},
        }
        if self.selection != SelectionRule():
            doc["selection"] = self.selection.as_dict()
        if self.stall is not None:
            doc["stall"] = self.stall.as_dict()
        doc |= reports
        doc["files"] = {
            "policy": {"name": self.policy_file, "sha256": sha256["policy"]},
            "classifier": {"name": self.classifier_file, "sha256": sha256["classifier"]},
        }
        return doc

    @classmethod
    def parse(cls, manifest: Any, root: Path, bar_length_m: float | None = None) -> Manifest:
        """Check a manifest document (``docs/bundle.md``) read from bundle ``root``, and return
        its typed view; ``bar_length_m``: the robot's b, which the bundle's must equal (within
        1 mm). The files it names are checked by ``load_bundle``.

        Raises:
            BundleError: with a message naming what is wrong.
        """
        _require(isinstance(manifest, dict), f"bundle {root}: {MANIFEST} must hold a JSON object")
        _require(
            manifest.get("format") == BUNDLE_FORMAT,
            f"bundle {root}: format is {manifest.get('format')!r}, expected {BUNDLE_FORMAT!r}",
        )
        _require(
            manifest.get("format_version") == BUNDLE_FORMAT_VERSION,
            f"bundle {root}: format_version {manifest.get('format_version')!r}, this software reads {BUNDLE_FORMAT_VERSION}",
        )
        _require(
            manifest.get("layout_version") == LAYOUT_VERSION,
            f"bundle {root}: observation/action layout version {manifest.get('layout_version')!r}, "
            f"this software uses {LAYOUT_VERSION} (docs/layout.md); retrain or re-export the policy",
        )
        _require(
            manifest.get("features_version") == FEATURES_VERSION,
            f"bundle {root}: classifier features version {manifest.get('features_version')!r}, this software uses {FEATURES_VERSION}",
        )
        b = manifest.get("bar_length_m")
        _require(
            isinstance(b, int | float)
            and not isinstance(b, bool)
            and math.isfinite(b)
            and 0.3 <= float(b) <= 5.0,
            f"bundle {root}: implausible bar_length_m {b!r}",
        )
        if bar_length_m is not None:
            _require(
                abs(float(b) - bar_length_m) <= BAR_LENGTH_TOLERANCE_M,
                f"bundle {root} was made for bar_length_m {b} m; this robot's is {bar_length_m:g} m "
                "([robot] bar_length_m)",
            )
        bounds = manifest.get("rest_bounds_b", [REST_MIN_B, REST_MAX_B])
        _require(
            isinstance(bounds, list)
            and len(bounds) == 2
            and all(isinstance(x, int | float) and not isinstance(x, bool) for x in bounds)
            and 0.0 < bounds[0] < bounds[1] < 1.5,
            f"bundle {root}: rest_bounds_b must be [min, max] in units of b, got {bounds!r}",
        )
        # the policy's actions were trained inside these bounds; the robot's range must hold them
        _require(
            REST_MIN_B <= bounds[0] < bounds[1] <= REST_MAX_B,
            f"bundle {root}: rest_bounds_b {bounds} is outside the robot's range "
            f"[{REST_MIN_B}, {REST_MAX_B}] b (onboard.robot.layout)",
        )
        try:
            SelectionRule.from_dict(manifest.get("selection"))
        except (ValueError, TypeError) as err:
            raise BundleError(f"bundle {root}: bad selection rule: {err}") from err
        try:
            StallRule.from_dict(manifest.get("stall"))
        except (ValueError, TypeError) as err:
            raise BundleError(f"bundle {root}: bad stall rule: {err}") from err
        files = manifest.get("files")
        _require(
            isinstance(files, dict) and {"policy", "classifier"} <= set(files),
            f"bundle {root}: manifest must list files.policy and files.classifier",
        )
        for role in ("policy", "classifier"):
            entry = files[role]
            _require(
                isinstance(entry, dict)
                and "name" in entry
                and isinstance(entry.get("sha256"), str)
                and _SHA256.fullmatch(entry["sha256"]) is not None,
                f"bundle {root}: files.{role} needs name and a sha256 of 64 hex digits",
            )
        return cls.from_dict(manifest)

    @classmethod
    def from_dict(cls, m: dict[str, Any]) -> Manifest:
        """Of a manifest ``parse`` has checked."""
        lo, hi = m.get("rest_bounds_b", [REST_MIN_B, REST_MAX_B])
        raw = m.get("training")
        training: dict[str, Any] = raw if isinstance(raw, dict) else {}
        return cls(
            float(m["bar_length_m"]),
            (float(lo), float(hi)),
            str(m.get("controller", "")),
            str(training.get("system", "")),
            str(training.get("terrain", "")),
            SelectionRule.from_dict(m.get("selection")),
            StallRule.from_dict(m.get("stall")),
            str(m["files"]["policy"]["name"]),
            str(m["files"]["classifier"]["name"]),
        )


@dataclass(frozen=True, eq=False)
class Bundle:
    """A verified bundle, ready to run (onnxruntime, one thread each)."""

    path: Path
    manifest: dict[str, Any]
    _policy: Any
    _classifier: Any
    _policy_input: str = field(init=False, default="")
    _classifier_input: str = field(init=False, default="")
    info: Manifest = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "info", Manifest.from_dict(self.manifest))
        # the input names, looked up once (``get_inputs()`` builds new objects on every call)
        object.__setattr__(self, "_policy_input", self._policy.get_inputs()[0].name)
        object.__setattr__(self, "_classifier_input", self._classifier.get_inputs()[0].name)

    @property
    def bar_length_m(self) -> float:
        return self.info.bar_length_m

    @property
    def selection(self) -> SelectionRule:
        """The frame rule the policy was made for (``selection`` in the manifest; absent: Eq. 10)."""
        return self.info.selection

    @property
    def stall(self) -> StallRule | None:
        """The stall recovery to run above the policy (``stall`` in the manifest; absent: none,
        the paper's controller; ``onboard.robot.stall``)."""
        return self.info.stall

    def policy(self, y: np.ndarray) -> np.ndarray:
        """Observation ``[45]`` or ``[n, 45]`` -> reduced action ``[24]`` / ``[n, 24]`` (units of b)."""
        y = np.asarray(y, dtype=np.float32)
        single = y.ndim == 1
        out = self._policy.run(None, {self._policy_input: y.reshape(-1, OBS_DIM)})[0]
        return out[0] if single else out

    def classify(self, features: np.ndarray) -> np.ndarray:
        """Features ``[72]`` or ``[n, 72]`` -> bottom face id(s)."""
        x = np.asarray(features, dtype=np.float32)
        single = x.ndim == 1
        out = self._classifier.run(None, {self._classifier_input: x.reshape(-1, N_FEATURES)})[0]
        out = np.asarray(out).astype(np.int64).reshape(-1)
        return out[0] if single else out


def inference_session(model: str | Path | bytes) -> Any:
    """An onnxruntime session on the CPU with one thread (a file path or the model's bytes)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    source = model if isinstance(model, bytes) else str(model)
    return ort.InferenceSession(source, opts, providers=["CPUExecutionProvider"])


def policy_layout(blob: bytes) -> int:
    """The observation layout (``docs/layout.md``) a policy ONNX reads, from its input "y":
    ``[n, 45]`` is layout 1, ``[n, 47]`` 2, ``[n, 57]`` 3. ValueError for bytes that are no ONNX
    model, or an input of another shape."""
    try:
        shape = inference_session(blob).get_inputs()[0].shape
    except Exception as err:  # onnxruntime's errors for a file that is no model
        raise ValueError(f"not a policy ONNX: {err}") from None
    if len(shape) != 2 or not isinstance(shape[1], int):
        raise ValueError(f"a policy input of shape {shape} is no observation layout")
    return layout_of(shape[1])


def onnx_policy(blob: bytes) -> Callable[[np.ndarray], np.ndarray]:
    """A policy ONNX (input "y") as a function: observation ``[45]`` -> reduced action ``[24]``
    (units of b), one thread."""
    sess = inference_session(blob)

    def run(y: np.ndarray) -> np.ndarray:
        return np.asarray(
            sess.run(None, {"y": np.asarray(y, dtype=np.float32).reshape(1, -1)})[0][0]
        )

    return run


def run_onnx(blob: bytes, x: np.ndarray) -> np.ndarray:
    """First output of an ONNX model on ``x`` (float32), one thread."""
    s = inference_session(blob)
    return np.asarray(s.run(None, {s.get_inputs()[0].name: np.asarray(x, dtype=np.float32)})[0])


def run_onnx_each(blob: bytes, x: np.ndarray) -> np.ndarray:
    """``run_onnx`` one row at a time, as the robot calls it (a batch takes the pruned kNN's
    full-search branch as soon as one of its rows needs it; one row at a time checks the branch
    each row takes on the robot)."""
    s = inference_session(blob)
    name = s.get_inputs()[0].name
    rows = np.asarray(x, dtype=np.float32)
    return np.concatenate(
        [np.asarray(s.run(None, {name: rows[i : i + 1]})[0]) for i in range(len(rows))]
    )


def _session(path: Path, what: str) -> Any:
    try:
        return inference_session(path)
    except Exception as err:  # onnxruntime raises its own exception types
        raise BundleError(f"{what} {path} is not a loadable ONNX model: {err}") from err


def _require(cond: bool, msg: str) -> None:
    if not cond:
        raise BundleError(msg)


def _inside(root: Path, name: Any, role: str) -> Path:
    """The path of a file the manifest names: a plain file name in the bundle's own directory
    (no directories, no ``..``, no link that leads out of it)."""
    _require(
        isinstance(name, str) and _FILE_NAME.fullmatch(name) is not None,
        f"bundle {root}: files.{role}.name {name!r} is not a plain file name inside the bundle "
        "(a name that leads outside the bundle is refused)",
    )
    fpath = root / name
    try:
        real, base = fpath.resolve(strict=True), root.resolve(strict=True)
    except (OSError, RuntimeError) as err:  # missing, or a link loop
        raise BundleError(f"bundle {root}: {role} file {name} is missing ({err})") from err
    _require(
        real.parent == base,
        f"bundle {root}: {role} file {name} is a link to {real}, outside the bundle",
    )
    return fpath


def load_bundle(path: str | Path, bar_length_m: float | None = None) -> Bundle:
    """Load and verify a bundle directory; ``bar_length_m``: the robot's b, which the bundle's
    must equal (within 1 mm).

    Raises:
        BundleError: with a message naming what is wrong.
    """
    root = resolve_bundle(path)
    _require(
        root.is_dir(),
        f"bundle {root} does not exist or is not a directory (a bare name is also looked for in "
        + ", ".join(str(d) for d in shipped_models_dirs())
        + ")",
    )
    mpath = root / MANIFEST
    _require(mpath.is_file(), f"bundle {root} has no {MANIFEST}")
    try:
        with open(mpath, "rb") as fh:
            raw = fh.read(MAX_MANIFEST_BYTES + 1)
        _require(len(raw) <= MAX_MANIFEST_BYTES, f"bundle {root}: {MANIFEST} is over 1 MiB")
        manifest = json.loads(raw.decode("utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError, MemoryError) as err:
        raise BundleError(f"bundle {root}: {MANIFEST} is not valid JSON ({err})") from err
    Manifest.parse(manifest, root, bar_length_m)
    files = manifest["files"]
    sessions = {}
    for role in ("policy", "classifier"):
        entry = files[role]
        fpath = _inside(root, entry["name"], role)
        _require(fpath.is_file(), f"bundle {root}: {role} file {entry['name']} is missing")
        try:
            digest = sha256_file(fpath)
        except OSError as err:
            raise BundleError(f"bundle {root}: cannot read {role} file: {err}") from err
        _require(
            digest == entry["sha256"],
            f"bundle {root}: {role} file {entry['name']} is corrupt (sha256 {digest[:12]}... != manifest {str(entry['sha256'])[:12]}...)",
        )
        sessions[role] = _session(fpath, role)
    bundle = Bundle(root, manifest, sessions["policy"], sessions["classifier"])
    # shape check with a real inference
    try:
        u = bundle.policy(np.zeros(OBS_DIM, dtype=np.float32))
        face = bundle.classify(np.zeros(N_FEATURES, dtype=np.float32))
    except Exception as err:
        raise BundleError(f"bundle {root}: a test inference failed: {err}") from err
    _require(
        np.shape(u) == (ACT_DIM,),
        f"bundle {root}: policy returns shape {np.shape(u)}, expected ({ACT_DIM},)",
    )
    _require(0 <= int(face) < 20, f"bundle {root}: classifier returned face {face}, expected 0..19")
    return bundle
