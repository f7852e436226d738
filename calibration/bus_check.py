"""Step 1 of the wizard: the bus check (every module answers, no faults, each module's encoder
follows its own commands: the numbering)."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from calibration.errors import BusProblem
from calibration.prompts import Prompter
from onboard.constants import Status
from onboard.spool import N_SPOOLS, SpoolParams

log = logging.getLogger("calibration")

STATUS_ESTOP = int(Status.ESTOP_LATCHED)


def module_list(ms: Any) -> str:
    return ", ".join(str(int(m)) for m in ms)


def bus_check(link: Any, ui: Prompter) -> None:
    """Step 1. Raises ``BusProblem`` with the message to show."""
    ui.say("\n== Step 1/6: bus check ==")
    link.wait(0.5)
    t = link.now
    table = link.table
    missing = np.flatnonzero(table.state_time < t - 0.2)
    if len(missing):
        raise BusProblem(
            f"modules missing from the bus: {module_list(missing)}. Check their power and CAN "
            "wiring (docs/numbering.md gives where each module sits), then run the wizard again."
        )
    estop = np.flatnonzero(table.status & STATUS_ESTOP)
    if len(estop):
        raise BusProblem(f"modules report an e-stop: {module_list(estop)}. Release it and rerun.")
    ui.say("  all 24 modules answer, no faults")
    # each module's encoder must follow its own motor command and only that one
    wrong = []
    middle = SpoolParams.nominal().angle(np.full(N_SPOOLS, 0.97))
    for m in range(N_SPOOLS):
        before = table.encoder_rad.copy()
        target = np.full(N_SPOOLS, np.nan)
        target[m] = before[m] + (1.0 if before[m] < middle[m] else -1.0)  # away from the ends
        try:
            link.move_to(target, speed_rad_s=4.0, tolerance_rad=0.1, timeout_s=3.0, settle_s=0.0)
        except Exception:  # did not move: reported below
            pass
        moved = np.abs(table.encoder_rad - before) > 0.5
        if not moved[m] or moved.sum() != 1:
            wrong.append((m, np.flatnonzero(moved)))
        print(f"\r  numbering: module {m + 1}/24", end="", file=ui.out, flush=True)
    ui.say("")
    if wrong:
        lines = [
            f"command to module {m} moved encoder(s) {module_list(got) or 'none'}"
            for m, got in wrong
        ]
        raise BusProblem(
            "the numbering does not match docs/numbering.md: " + "; ".join(lines) + "."
        )
    ui.say("  every module's encoder follows its own command: numbering matches docs/numbering.md")
