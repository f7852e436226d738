"""Onboard service benchmark: ``python -m sim.bench_onboard``.

Runs the service as its own process against the simulated robot (lock-step over the TCP hub,
Flat/Normal, shipped bundle) for ``--seconds`` of simulated time and prints the service's
per-tick compute time (p50/p99 of the 10 Hz control ticks, which include the classifier and the
policy, and of all 50 Hz PID ticks; wall clock, and the control ticks' CPU time) and its peak
resident memory. Targets on the dev machine:
control-tick p50 <= 1 ms, RSS <= 150 MiB.
"""

from __future__ import annotations

import argparse
import tempfile

from sim.hil import run_hil


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m sim.bench_onboard",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--seconds", type=float, default=120.0, help="simulated seconds (10 control ticks each)"
    )
    p.add_argument("--bundle", default="models/quickstep-flat-normal")
    a = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        res = run_hil(seconds=a.seconds, bundle=a.bundle, transport="tcp", out_dir=tmp)
    s = res.service
    print(
        f"service ticks: control={int(s['control_ticks'])} pid={int(s['ticks'])} overruns={int(s['overruns'])}"
    )
    print(
        "control tick CPU time (thread_time: excludes time spent waiting for the CPU): "
        f"p50={s['control_tick_cpu_p50_ms']:.3f} ms p99={s['control_tick_cpu_p99_ms']:.3f} ms"
    )
    print(
        f"onboard: control_tick_p50_ms={s['control_tick_p50_ms']:.3f} control_tick_p99_ms={s['control_tick_p99_ms']:.3f} "
        f"pid_tick_p50_ms={s['pid_tick_p50_ms']:.3f} pid_tick_p99_ms={s['pid_tick_p99_ms']:.3f} rss_mib={s['peak_rss_mib']:.0f}"
    )
    stages = {k[len("stage_") : -3]: v for k, v in s.items() if k.startswith("stage_")}
    print("policy-step stages, mean ms: " + " ".join(f"{k}={v:.3f}" for k, v in stages.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
