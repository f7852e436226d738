"""Step 2 of the wizard: the spool model's measurements (``docs/calibration.md``).

The wizard turns every spool to ``POSITIONS_M``, round after round, and asks the technician the
24 cable lengths each time. Every answer is checked against what the robot was commanded: the
length the spool should have at the angle it reached, by the module's own fit once it has enough
points, else by the nominal spool with the spread real spools have around it. An answer far from
it is refused with both numbers (typing it again keeps it: the cable may really be that long);
``undo`` takes back the previous answer of the same position. After the fits, a spool whose fit
is refused can be measured again on its own (``remeasure``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from calibration.errors import AnswerError
from calibration.fit import LAYER_SIGMAS, SpoolFit, fit_spool, layer_precision
from calibration.prompts import Prompter, parse_number
from calibration.state import State
from onboard.spool import N_SPOOLS, SpoolParams

POSITIONS_M = (1.38, 0.98, 0.62)  # nominal-model rest lengths the spools are turned to
# (inside the travel of a spool whose radius or offset is 10 % / 20 mm off nominal)
LENGTH_RANGE_MM = (200.0, 2500.0)
# how far an answer may be from the nominal spool's length at the reached angle: a real spool's
# radius is within 10 % and its offset within 20 mm of the design (docs/calibration.md), so
# 25 mm plus 12 % of the length spooled out from the nominal length at encoder zero
NOMINAL_SLACK_MM, NOMINAL_SLACK_REL = 25.0, 0.12
OWN_FIT_POINTS = 5  # from this many points on, a module's own fit predicts its next length
OWN_FIT_SLACK_MM = 10.0  # ... to within this (plus 5 RMS residuals): a slip of the rule or a typo
UNDO = "undo"


def round_positions(r: int) -> list[int]:
    """The positions of round ``r`` in the order measured: back and forth, so repeats are
    independent."""
    order = list(range(len(POSITIONS_M)))
    return order if r % 2 == 0 else order[::-1]


def spool_points(
    state: State, before_round: int | None = None
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per module, the (encoder angle, length) pairs measured (before round ``before_round``)."""
    rows = [x for x in state.measurements if before_round is None or x["repeat"] < before_round]
    th = [np.array([x["theta_rad"] for x in rows if x["module"] == m]) for m in range(N_SPOOLS)]
    y = [np.array([x["length_m"] for x in rows if x["module"] == m]) for m in range(N_SPOOLS)]
    return th, y


def fit_all(state: State) -> list[SpoolFit]:
    return [fit_spool(th, y) for th, y in zip(*spool_points(state), strict=True)]


def expected_length_mm(state: State, module: int, theta_rad: float) -> tuple[float, float]:
    """(the length module ``module`` should have at ``theta_rad``, how far an answer may be
    from it), mm: by its own fit once it has ``OWN_FIT_POINTS`` plausible points, else by the
    nominal spool."""
    rows = [x for x in state.measurements if x["module"] == module]
    if len(rows) >= OWN_FIT_POINTS:
        fit = fit_spool(
            np.array([x["theta_rad"] for x in rows]), np.array([x["length_m"] for x in rows])
        )
        if fit.ok:
            length = fit.length_at_zero_m - fit.radius_m * theta_rad
            length -= 0.5 * fit.layer_m_per_rad * theta_rad**2
            return 1000 * length, OWN_FIT_SLACK_MM + 5000 * fit.residual_m
    nominal = SpoolParams.nominal()
    length = float(nominal.rest_length(np.full(N_SPOOLS, theta_rad))[module])
    zero = float(nominal.rest_length(np.zeros(N_SPOOLS))[module])
    return 1000 * length, NOMINAL_SLACK_MM + NOMINAL_SLACK_REL * 1000 * abs(zero - length)


def parse_length(expected_mm: float, slack_mm: float) -> Callable[[str], float | str]:
    """A length answer: ``undo``, or a number in ``LENGTH_RANGE_MM`` within ``slack_mm`` of
    ``expected_mm``; one outside is refused once with both numbers, and kept when the same
    number is typed again."""
    plain = parse_number(*LENGTH_RANGE_MM, "mm")
    refused: list[float] = []

    def parse(raw: str) -> float | str:
        if raw.strip().lower() in ("u", UNDO):
            return UNDO
        mm = plain(raw)
        if abs(mm - expected_mm) > slack_mm and mm not in refused:
            refused.append(mm)
            raise AnswerError(
                f"{mm:g} mm is {abs(mm - expected_mm):.0f} mm from the {expected_mm:.0f} mm this "
                f"spool should show at the angle it was turned to (a typo or the wrong cable?); "
                f"measure again, or type {mm:g} once more to keep it"
            )
        return mm

    return parse


def _measure_position(
    link: Any, ui: Prompter, state: State, p: int, r: int, modules: list[int]
) -> None:
    """Turn the spools to position ``p`` of round ``r`` and ask the lengths of ``modules``
    (those not measured there yet)."""
    done = {(m["position"], m["repeat"], m["module"]) for m in state.measurements}
    ask = [m for m in modules if (p, r, m) not in done]
    if not ask:
        return
    k = round_positions(r).index(p)
    ui.say(
        f"\n  Round {r + 1}, position {k + 1}/{len(POSITIONS_M)}: turning the spools "
        f"(nominal {POSITIONS_M[p]:.2f} m) ..."
    )
    # a fresh spot each repeat, at most 2.45 rad from the position (the travel's margin)
    shift = 0.7 * (r % 4) + 0.35 * ((r // 4) % 2)
    reached = link.move_to(SpoolParams.nominal().angle(np.full(N_SPOOLS, POSITIONS_M[p])) + shift)
    i = 0
    while i < len(ask):
        m = ask[i]
        expected, slack = expected_length_mm(state, m, float(reached[m]))
        answer = ui.ask(
            f"length.p{p}.r{r}.m{m:02d}",
            f"    cable of module {m:02d}: length in mm (undo: take back the last one)",
            parse_length(expected, slack),
        )
        if answer == UNDO:
            if i == 0:
                ui.say("    nothing to take back at this position")
                continue
            i -= 1
            last = state.measurements.pop()
            state.save()
            ui.say(f"    took back module {last['module']:02d}'s {1000 * last['length_m']:g} mm")
            continue
        state.measurements.append(
            {
                "position": p,
                "repeat": r,
                "module": m,
                "theta_rad": float(reached[m]),
                "length_m": float(answer) / 1000.0,
            }
        )
        state.save()
        i += 1


def measure_spools(
    link: Any,
    ui: Prompter,
    state: State,
    repeats: int,
    tolerance: float = 0.0,
    max_repeats: int = 0,
) -> None:
    """Step 2: turn the spools to each position, ask the 24 lengths; ``repeats`` rounds, then
    (``tolerance`` > 0) more rounds of the spools whose layering term is not yet known to within
    ``tolerance`` (``LAYER_SIGMAS`` standard errors, ``calibration.fit.layer_precision``), up to
    ``max_repeats`` rounds in all, if the technician says so (the default is no: it can take
    hours)."""
    ui.say("\n== Step 2/6: spool model ==")
    ui.say(
        "  At each position, measure every cable from the mark at its spool exit to the centre "
        "of its end loop, pulled straight by hand, in millimetres (steel rule, to 0.5 mm)."
    )
    steps = state.data["steps"]
    r = 0
    while r < max(repeats, max_repeats if tolerance > 0 else 0):
        modules = list(range(N_SPOOLS))
        if r >= repeats:
            sigma, rel = layer_precision(*spool_points(state, before_round=r))
            spread = LAYER_SIGMAS * rel
            modules = [int(m) for m in np.flatnonzero(spread > tolerance)]
            worst = int(np.argmax(spread))
            if not modules:
                ui.say(
                    f"\n  layering known to within {100 * spread.max():.1f} % on every spool "
                    f"({LAYER_SIGMAS:.0f} standard errors; measurements scatter "
                    f"{1000 * sigma:.2f} mm): enough"
                )
                break
            if "more_rounds" not in steps:
                # rounds each spool needs: the standard error falls as 1/sqrt(rounds)
                need = np.minimum(np.ceil(r * (spread / tolerance) ** 2), max_repeats) - r
                more = int(need.max())
                lengths = int(len(POSITIONS_M) * need[need > 0].sum())
                ui.say(
                    f"\n  After {r} rounds the layering term is known to within "
                    f"{100 * spread.max():.1f} % (module {worst:02d}; {LAYER_SIGMAS:.0f} standard "
                    f"errors, measurements scatter {1000 * sigma:.2f} mm); {len(modules)} spools "
                    f"are above the {100 * tolerance:.1f} % tolerance. About {more} more rounds "
                    f"of those spools (~{lengths} lengths, at about 5 s each: "
                    f"~{lengths * 5 / 3600:.1f} h) would bring every spool within it. "
                    "The other parameters are already known far better; without more rounds "
                    "the calibration is still usable."
                )
                steps["more_rounds"] = ui.yes("more", "Measure the layering further?", False)
                state.save()
            if not steps["more_rounds"]:
                break
            ui.say(
                f"\n  Round {r + 1}: {len(modules)} spools above {100 * tolerance:.1f} % "
                f"(worst {100 * spread.max():.1f} %, module {worst:02d})"
            )
        for p in round_positions(r):
            _measure_position(link, ui, state, p, r, modules)
        r += 1
    else:
        if tolerance > 0 and r > repeats:
            _, rel = layer_precision(*spool_points(state))
            ui.say(
                f"\n  stopped after {r} rounds (--max-repeats): layering known to within "
                f"{100 * LAYER_SIGMAS * rel.max():.1f} %"
            )


def remeasure(link: Any, ui: Prompter, state: State, modules: list[int]) -> None:
    """Measure ``modules`` again, alone: their earlier lengths are dropped and every round and
    position they had is asked again (the other spools' measurements stand)."""
    rounds = sorted({x["repeat"] for x in state.measurements if x["module"] in modules})
    state.data["measurements"] = [x for x in state.measurements if x["module"] not in modules]
    state.save()
    for r in rounds:
        for p in round_positions(r):
            _measure_position(link, ui, state, p, r, modules)
