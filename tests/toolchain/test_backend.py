"""The execution backends (issue 20, docs/cluster.md): the local pool needs no Ray; the Ray
backend gives the local pool's results, bit for bit, in-process (default suite) and on a local
two-node cluster started with ``ray start`` (slow)."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests import shipped
from toolchain.backend import BackendConfig, from_env

TINY = (
    'system = "normal"\nterrain = "flat"\niterations = 1\nrollouts = 4\nsteps = 30\nepochs = 2\n'
    "max_points = 60\nworkers = 2\n[cstep]\nt_sub = 5\n"
)
TIMINGS = ("rollout_s", "c_step_s", "c_step_gmm_s", "s_step_s", "wall_s")


def test_the_backend_comes_from_the_environment_and_is_checked():
    assert from_env({}) == BackendConfig()
    cfg = from_env({"SUPERBALL_BACKEND": "ray", "SUPERBALL_RAY_ADDRESS": "auto",
                    "SUPERBALL_RAY_WORKERS": "3"})  # fmt: skip
    assert cfg == BackendConfig("ray", "auto", 3)
    with pytest.raises(ValueError, match="backend must be one of"):
        from_env({"SUPERBALL_BACKEND": "slurm"})
    with pytest.raises(ValueError, match="integer"):
        from_env({"SUPERBALL_RAY_WORKERS": "many"})


def test_without_the_extra_training_and_evaluation_import_no_ray(tmp_path):
    """A user's install without ``cluster``: Ray made unimportable, the local pool evaluates
    and trains, and nothing imported Ray."""
    code = (
        "import sys; sys.modules['ray'] = None\n"
        "from toolchain.cli import main\n"
        f"assert main(['eval', '--quickstep', {shipped.quickstep_json()!r}, '--trials', '2',"
        f" '--seconds', '1', '--workers', '2', '--no-progress', '--out', r'{tmp_path / 'e'}']) == 0\n"
        f"open(r'{tmp_path / 'c.toml'}', 'w').write({TINY!r})\n"
        f"assert main(['train', '--config', r'{tmp_path / 'c.toml'}', '--out',"
        f" r'{tmp_path / 'r'}', '--no-progress']) == 0\n"
        "assert sys.modules['ray'] is None\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    line = json.loads((tmp_path / "r" / "backend.jsonl").read_text())
    assert line == {"from_iteration": 0, "backend": "local", "address": "", "workers": 2}


def _collect(ep, seed):
    from toolchain.controllers import quickstep

    ctrl = quickstep(np.full(24, 0.45), ep.cfg.robot.b)
    from toolchain.rollout import collect

    r = collect(ep, ctrl, seed, 20)
    return r.node_pos[-1], r.action


def _square(x):
    return x * x


def _die_once(ep, marker, seed):
    """The first call kills its worker process mid-task (as a lost node would)."""
    if not os.path.exists(marker):
        Path(marker).write_text("died")
        os._exit(1)
    return _collect(ep, seed)


def test_ray_runs_the_pools_work_with_the_same_results(tmp_path):
    """The default suite's Ray smoke: rollouts on simulator actors and plain tasks (the C-step's
    chunks) on an in-process Ray instance equal the local pool's, bit for bit; actors of one
    world are reused by the next call; a worker that dies mid-task is restarted and its task
    run again, with the same result."""
    ray = pytest.importorskip("ray")
    from sim.physics.worldspec import WorldSpec
    from toolchain import backend, ray_backend
    from toolchain.pool import map_plain, run_parallel

    spec, seeds = WorldSpec(), [[5], [6], [7]]
    local = list(run_parallel(spec, _collect, seeds, 2))
    ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR")
    try:
        backend.configure(BackendConfig("ray"))
        far = list(run_parallel(spec, _collect, seeds))
        actors = ray_backend.actors_for(spec, backend.current())
        assert len(actors) == 2
        again = list(run_parallel(spec, _collect, seeds[:1]))
        assert ray_backend.actors_for(spec, backend.current()) is actors  # reused
        assert map_plain(_square, [1, 2, 3], 2) == [1, 4, 9]
        marker = str(tmp_path / "died")
        retried = list(run_parallel(spec, _die_once, [[marker, 5], [marker, 6]]))
        assert os.path.exists(marker)
    finally:
        backend.configure(BackendConfig())
        ray_backend.shutdown()
    for (xa, ua), (xb, ub) in zip(local, far, strict=True):
        np.testing.assert_array_equal(xa, xb)
        np.testing.assert_array_equal(ua, ub)
    np.testing.assert_array_equal(again[0][0], local[0][0])
    for (xa, _), (xb, _) in zip(local[:2], retried, strict=True):
        np.testing.assert_array_equal(xa, xb)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _ray(*args: str, env: dict[str, str]) -> None:
    exe = shutil.which("ray", path=str(Path(sys.executable).parent))
    assert exe, "the ray CLI (the cluster extra)"
    subprocess.run([exe, *args], check=True, capture_output=True, text=True, env=env, timeout=180)


@pytest.mark.slow
def test_a_two_node_local_cluster_trains_and_evaluates_as_the_local_pool(tmp_path):
    """``ray start --head`` and a second node (``ray start --address``) on 127.0.0.1, one CPU
    each; one training iteration and an evaluation through it equal the local pool's."""
    pytest.importorskip("ray")
    import tempfile

    port = _free_port()
    # Ray's sockets live under its temp dir, and a unix socket path has at most 107 bytes
    short = tempfile.mkdtemp(prefix="ray-", dir="/tmp")
    env = dict(os.environ, RAY_TMPDIR=short)
    cfg = tmp_path / "c.toml"
    cfg.write_text(TINY)
    evaluate = ["eval", "--quickstep", shipped.quickstep_json(), "--trials", "3",
                "--seconds", "4", "--no-progress"]  # fmt: skip
    py = [sys.executable, "-m", "toolchain"]
    try:
        _ray("start", "--head", f"--port={port}", "--node-ip-address=127.0.0.1", "--num-cpus=1",
             "--include-dashboard=false", "--disable-usage-stats", env=env)  # fmt: skip
        _ray("start", f"--address=127.0.0.1:{port}", "--node-ip-address=127.0.0.1",
             "--num-cpus=1", "--disable-usage-stats", env=env)  # fmt: skip
        far = [*py, "--backend", "ray", "--ray-address", f"127.0.0.1:{port}"]
        for argv in (
            [*far, "train", "--config", str(cfg), "--out", str(tmp_path / "ray-run")],
            [*far, *evaluate, "--out", str(tmp_path / "ray-eval")],
        ):
            subprocess.run(argv, check=True, env=env, timeout=900)
    finally:
        _ray("stop", "--force", env=env)
        shutil.rmtree(short, ignore_errors=True)
    for argv in (
        [*py, "train", "--config", str(cfg), "--out", str(tmp_path / "local-run")],
        [*py, *evaluate, "--workers", "2", "--out", str(tmp_path / "local-eval")],
    ):
        subprocess.run(argv, check=True, timeout=900)

    def metrics(run):
        m = json.loads((tmp_path / run / "metrics.jsonl").read_text())
        return {k: v for k, v in m.items() if k not in TIMINGS}

    assert metrics("ray-run") == metrics("local-run")
    ray_line = json.loads((tmp_path / "ray-run" / "backend.jsonl").read_text())
    assert ray_line["backend"] == "ray" and ray_line["address"] == f"127.0.0.1:{port}"
    assert ray_line["workers"] == 2 and ray_line["nodes"] == 2
    a, b = (
        json.loads((tmp_path / d / "results.json").read_text()) for d in ("ray-eval", "local-eval")
    )
    assert a["per_trial"] == b["per_trial"]


def _pid(ep, _):
    return os.getpid()


def test_workers_are_replaced_after_their_tasks_when_asked():
    """tasks_per_worker: a fresh process (its world built again) after that many tasks, for
    tasks whose memory the simulator keeps (docs/platform-facts.md, section 2)."""
    from sim.physics.worldspec import WorldSpec
    from toolchain.pool import run_parallel

    pids = list(run_parallel(WorldSpec(), _pid, [(i,) for i in range(6)], 2, tasks_per_worker=1))
    assert len(set(pids)) == 6  # every task in a process of its own
    pids = list(run_parallel(WorldSpec(), _pid, [(i,) for i in range(6)], 2))
    assert len(set(pids)) <= 2
