"""The model registry (``models/registry.toml``, ``docs/results.md``): every bundle we report, by
name, with the sha256 of its files, the run it came from, the evaluations (index ids) that
measured it, the one row ``toolchain eval --bundle NAME`` reproduces, and the commit of the code
that built it. Configs, commands and tests name bundles by these names.

Light on purpose (tomllib and hashlib): the service and the wizard resolve names with it."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

from onboard.bundle import MANIFEST, sha256_file, shipped_models_dirs

REGISTRY = "registry.toml"
FILES = ("policy.onnx", "classifier.onnx", MANIFEST)


class RegistryError(ValueError):
    """A registry that cannot be read, or a bundle that does not match its entry."""


@dataclass(frozen=True)
class Entry:
    name: str
    description: str
    source: str  # the training run (or search) and the pick from it, in words
    row: str  # the index id that `toolchain eval --bundle NAME` reproduces
    evaluations: tuple[str, ...]  # every index id that measured this bundle's policy
    commit: str  # the code that built the bundle
    sha256: dict[str, str]  # file name -> sha256 (FILES)

    @classmethod
    def parse(cls, name: str, d: object) -> Entry:
        if not isinstance(d, dict):
            raise RegistryError(f"registry entry {name!r} is not a table")
        want = {"description", "source", "row", "evaluations", "commit", "sha256"}
        missing, extra = want - d.keys(), d.keys() - want
        if missing or extra:
            raise RegistryError(
                f"registry entry {name!r}: missing {sorted(missing)}, unknown {sorted(extra)}"
            )
        sha = d["sha256"]
        if not isinstance(sha, dict) or set(sha) != set(FILES):
            raise RegistryError(f"registry entry {name!r}: sha256 must name exactly {FILES}")
        evals = d["evaluations"]
        if not isinstance(evals, list) or d["row"] not in evals:
            raise RegistryError(f"registry entry {name!r}: 'row' must be one of 'evaluations'")
        return cls(
            name,
            str(d["description"]),
            str(d["source"]),
            str(d["row"]),
            tuple(str(e) for e in evals),
            str(d["commit"]),
            {str(k): str(v) for k, v in sha.items()},
        )


def registry_file() -> Path:
    """The first ``registry.toml`` among the folders bundles are looked for in."""
    for d in shipped_models_dirs():
        if (d / REGISTRY).is_file():
            return d / REGISTRY
    raise RegistryError(f"no {REGISTRY} in {', '.join(str(d) for d in shipped_models_dirs())}")


def load_registry(path: Path | None = None) -> dict[str, Entry]:
    path = path or registry_file()
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise RegistryError(f"{path}: {err}") from err
    return {name: Entry.parse(name, d) for name, d in doc.items()}


def verify(entry: Entry, folder: Path) -> list[str]:
    """What differs between bundle ``folder`` and its registry entry (empty: it matches)."""
    problems = []
    for f in FILES:
        p = folder / f
        if not p.is_file():
            problems.append(f"{entry.name}: {p} is missing")
        elif sha256_file(p) != entry.sha256[f]:
            problems.append(f"{entry.name}: {p} does not have the registry's sha256")
    return problems


def file_hashes(folder: Path) -> dict[str, str]:
    """The ``sha256`` table of a bundle folder, as the registry records it."""
    return {f: sha256_file(folder / f) for f in FILES}
