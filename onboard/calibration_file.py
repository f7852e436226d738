"""The calibration file the onboard service loads (format in ``docs/calibration.md``).

TOML, versioned and dated, one ``[[spool]]`` table per module in module order (module id = cable
id), each with the spool model (``onboard.spool``), the PID gains and the fit residuals, and
optionally (written by the wizard's step 6; on every module or on none) the module's IMU
mounting: ``imu_rotvec_rad``, the rotation R from the designed mounting (reading = R @ the
designed module's reading) as a rotation vector. The nominal file
``onboard/data/calibration-nominal.toml`` is the shipped default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from onboard.constants import MOTOR_MAX_VELOCITY_RAD_S
from onboard.errors import CalibrationFileError
from onboard.robot.orientation import matrix_to_rotvec, rotvecs_to_matrices
from onboard.schema import from_toml
from onboard.spool import N_SPOOLS, SpoolParams

CALIBRATION_FORMAT_VERSION = 1
NOMINAL = "calibration-nominal.toml"


# Ranges of the PID gains, from the loop they close (docs/calibration.md): the spool angle is the
# integral of the motor's velocity, behind 1.5 control periods (30 ms at 50 Hz) of delay.
# * kp: above 40 rad/s per rad even a motor with no lag of its own has about 20 degrees of phase
#   margin left (crossover at kp: 90 deg - 40 rad/s * 0.03 s = 90 - 69 = 21 deg): it rings or
#   oscillates. The wizard computes 7.5-19.6 for motor time constants of 120-20 ms.
# * ki: at most 40 (the wizard's rule ki = kp^2 / 40 at the largest kp; it computes 1.4-9.6).
# * kd: under 0.5. The derivative term feeds the spool's velocity back with gain kd; with the
#   delay that loop is unstable from kd = 1 (the wizard computes 0: the motor's lag damps).
# * max_velocity_rad_s: the motors' top speed (onboard.constants.MOTOR_MAX_VELOCITY_RAD_S).
# Outside them a value is a typo or a wrong unit, not a tuning, and the file is refused.
PID_RANGES = {
    "kp": (0.0, 40.0),  # (0, 40]
    "ki": (0.0, 40.0),
    "kd": (0.0, 0.5),
    "max_velocity_rad_s": (0.0, MOTOR_MAX_VELOCITY_RAD_S),  # (0, 34]
}


@dataclass(frozen=True)
class PidGains:
    kp: float  # (rad/s) per rad of spool-angle error
    ki: float  # (rad/s) per (rad s)
    kd: float  # (rad/s) per (rad/s)
    max_velocity_rad_s: float

    def __post_init__(self) -> None:
        for name, (lo, hi) in PID_RANGES.items():
            v = getattr(self, name)
            ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            if not (ok and lo <= v <= hi):
                raise CalibrationFileError(
                    f"PID gain {name} must be a finite number in [{lo:g}, {hi:g}], got {v!r}"
                )
        if self.max_velocity_rad_s <= 0 or self.kp <= 0:
            raise CalibrationFileError("PID kp and max_velocity_rad_s must be > 0")


@dataclass(frozen=True, eq=False)
class Calibration:
    version: int
    date: str
    robot: str
    spools: SpoolParams
    pid: tuple[PidGains, ...]  # [24]
    residual_m: np.ndarray  # [24] RMS fit residual of each spool model (NaN: not fitted)
    source: str
    # [24, 3, 3] IMU mounting (reading = R @ designed reading); None: as designed
    imu_rotation: np.ndarray | None = None

    def pid_arrays(self) -> dict[str, np.ndarray]:
        return pid_arrays(self.pid)


def pid_arrays(gains: tuple[PidGains, ...] | list[PidGains]) -> dict[str, np.ndarray]:
    """Per-spool gains as arrays ``[24]`` keyed like ``SpoolPid``'s arguments."""
    return {
        k: np.array([getattr(g, k) for g in gains])
        for k in ("kp", "ki", "kd", "max_velocity_rad_s")
    }


def _finite(where: str, key: str, v: float) -> None:
    if not math.isfinite(v):
        raise ValueError(f"{where} {key} must be a finite number, got {v!r}")


@dataclass(frozen=True)
class _SpoolTable:
    """One ``[[spool]]`` table as the file holds it (``onboard.schema`` checks the types)."""

    module: int
    radius_m: float
    layer_m_per_rad: float
    length_at_zero_m: float
    kp: float
    ki: float
    kd: float
    max_velocity_rad_s: float
    residual_m: float = math.nan  # absent: not fitted
    imu_rotvec_rad: list[Any] | None = None  # checked below: three finite numbers, |v| <= pi

    def __post_init__(self) -> None:
        w = f"[spool {self.module}]"
        for key in ("radius_m", "layer_m_per_rad", "length_at_zero_m"):
            _finite(w, key, getattr(self, key))
        if not self.residual_m >= 0 and not math.isnan(self.residual_m):
            raise ValueError(f"{w} residual_m must be >= 0, got {self.residual_m}")
        if not 0.003 < self.radius_m < 0.03:
            raise ValueError(f"{w} radius_m {self.radius_m} is implausible (expected 3-30 mm)")
        if not 0 <= self.layer_m_per_rad < 1e-3:
            raise ValueError(f"{w} layer_m_per_rad {self.layer_m_per_rad} is implausible")
        if not 0.5 < self.length_at_zero_m < 3.0:
            raise ValueError(f"{w} length_at_zero_m {self.length_at_zero_m} is implausible")
        if self.imu_rotvec_rad is not None:
            _rotvec(self.imu_rotvec_rad, w)
        try:
            self.gains()
        except CalibrationFileError as err:
            raise ValueError(f"{w} {err}") from None

    def gains(self) -> PidGains:
        return PidGains(self.kp, self.ki, self.kd, self.max_velocity_rad_s)


@dataclass(frozen=True)
class _CalibrationTable:
    format_version: int
    spool: list[_SpoolTable]
    date: str = ""
    robot: str = ""

    def __post_init__(self) -> None:
        if self.format_version != CALIBRATION_FORMAT_VERSION:
            raise ValueError(
                f"format_version {self.format_version!r}, this software reads {CALIBRATION_FORMAT_VERSION}"
            )
        if len(self.spool) != N_SPOOLS:
            raise ValueError(f"needs exactly {N_SPOOLS} [[spool]] tables, found {len(self.spool)}")
        for i, s in enumerate(self.spool):
            if s.module != i:
                raise ValueError(f"[spool {i}] tables must be in module order with module = {i}")
        imu = sum(s.imu_rotvec_rad is not None for s in self.spool)
        if imu not in (0, N_SPOOLS):
            raise ValueError(
                f"imu_rotvec_rad is given for {imu} of {N_SPOOLS} modules (all or none)"
            )


def parse_calibration(text: str, source: str = "<string>") -> Calibration:
    """Parse and validate calibration TOML (``onboard.schema``); ``CalibrationFileError`` says
    what is wrong."""
    try:
        doc = from_toml(text, _CalibrationTable, source)
        spools = doc.spool
        params = SpoolParams(
            np.array([s.radius_m for s in spools]),
            np.array([s.layer_m_per_rad for s in spools]),
            np.array([s.length_at_zero_m for s in spools]),
        )
    except ValueError as err:  # ConfigError, or SpoolParams' own check
        msg = str(err)
        raise CalibrationFileError(msg if msg.startswith(source) else f"{source}: {msg}") from None
    imu = [_rotvec(s.imu_rotvec_rad, "") for s in spools if s.imu_rotvec_rad is not None]
    return Calibration(
        doc.format_version,
        doc.date,
        doc.robot,
        params,
        tuple(s.gains() for s in spools),
        np.array([s.residual_m for s in spools]),
        source,
        rotvecs_to_matrices(np.array(imu)) if imu else None,
    )


def _rotvec(v: Any, where: str) -> np.ndarray:
    ok = (
        isinstance(v, list)
        and len(v) == 3
        and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
    )
    a = np.array(v, dtype=np.float64) if ok else np.full(3, np.nan)
    if not np.all(np.isfinite(a)) or np.linalg.norm(a) > math.pi + 1e-4:  # 6-decimal rounding
        raise CalibrationFileError(
            f"{where} imu_rotvec_rad must be three finite numbers, a rotation of at most pi "
            f"rad, got {v!r}"
        )
    return a


def load_calibration(path: str | Path | None = None) -> Calibration:
    """Load a calibration file, or the shipped nominal one when ``path`` is None."""
    if path is None:
        text = resources.files("onboard.data").joinpath(NOMINAL).read_text()
        return parse_calibration(text, f"nominal ({NOMINAL})")
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise CalibrationFileError(f"cannot read calibration file {p}: {err}") from err
    return parse_calibration(text, str(p))


def dump_calibration(
    spools: SpoolParams,
    pid: list[PidGains] | tuple[PidGains, ...],
    *,
    date: str,
    robot: str,
    residual_m: np.ndarray | None = None,
    comment: str = "",
    imu_rotation: np.ndarray | None = None,
) -> str:
    """The TOML text of a calibration (the wizard writes it; the nominal file was made by it)."""
    lines = [f"# {line}" for line in comment.splitlines()] if comment else []
    lines += [
        f"format_version = {CALIBRATION_FORMAT_VERSION}",
        f'date = "{date}"',
        f'robot = "{robot}"',
        "",
    ]
    res = np.full(N_SPOOLS, np.nan) if residual_m is None else residual_m
    for i in range(N_SPOOLS):
        g = pid[i]
        lines += [
            "[[spool]]",
            f"module = {i}",
            f"radius_m = {spools.radius_m[i]:.7g}",
            f"layer_m_per_rad = {spools.layer_m_per_rad[i]:.7g}",
            f"length_at_zero_m = {spools.length_at_zero_m[i]:.7g}",
        ]
        if np.isfinite(res[i]):
            lines.append(f"residual_m = {res[i]:.3g}")
        if imu_rotation is not None:
            lines.append(_imu_line(imu_rotation[i]))
        lines += [
            f"kp = {g.kp:.6g}",
            f"ki = {g.ki:.6g}",
            f"kd = {g.kd:.6g}",
            f"max_velocity_rad_s = {g.max_velocity_rad_s:.6g}",
            "",
        ]
    return "\n".join(lines)


def _imu_line(rotation: np.ndarray) -> str:
    v = matrix_to_rotvec(np.asarray(rotation, dtype=np.float64))
    return "imu_rotvec_rad = [" + ", ".join(f"{x:.6f}" for x in v) + "]"


def with_imu_rotation(text: str, imu_rotation: np.ndarray) -> str:
    """Calibration TOML ``text`` with every module's ``imu_rotvec_rad`` set (added after its
    ``module = i`` line, or replaced); the rest of the text, comments included, is kept."""
    out: list[str] = []
    for line in text.splitlines():
        if line.startswith("imu_rotvec_rad"):
            continue
        out.append(line)
        key, _, value = line.partition("=")
        if key.strip() == "module" and value.strip().isdigit() and int(value) < len(imu_rotation):
            out.append(_imu_line(imu_rotation[int(value)]))
    return "\n".join(out) + "\n"


NOMINAL_PID = PidGains(kp=8.0, ki=1.0, kd=0.0, max_velocity_rad_s=34.0)


def main(argv: list[str] | None = None) -> int:
    """``python -m onboard.calibration_file --nominal``: print the nominal calibration file."""
    import sys

    from onboard import cli

    p = cli.ArgumentParser(prog="python -m onboard.calibration_file", description=main.__doc__)
    p.add_argument("--nominal", action="store_true", help="print the shipped nominal file")
    p.add_argument("--check", metavar="FILE", help="validate a calibration file")
    a = p.parse_args(argv)
    if a.check:
        try:
            c = load_calibration(a.check)
        except CalibrationFileError as err:
            print(f"{p.prog}: invalid: {cli.one_line(err)}", file=sys.stderr)
            return 1
        print(f"ok: {c.source}, {c.robot}, {c.date}")
        return 0
    if a.nominal:
        sys.stdout.write(nominal_text())
        return 0
    p.print_help()
    return 2


def nominal_text() -> str:
    return dump_calibration(
        SpoolParams.nominal(),
        [NOMINAL_PID] * N_SPOOLS,
        date="2026-12-12",
        robot="SBv2 nominal",
        comment="Nominal calibration shipped as the default: SBv2 design values, not measured.\n"
        "Regenerate: python -m onboard.calibration_file --nominal > onboard/data/calibration-nominal.toml",
    )


if __name__ == "__main__":
    raise SystemExit(main())
