"""The one worker pool (``hmer_data.pool``): every job once, results in job order when asked, a
worker's error raised where the pool was called, and the same episodes on Ray as on local processes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hmer_data.pool import WorkerError, check_backend, map_jobs
from hmer_data.seeds import TUNING

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
HANG = 3600  # s: a hang fails the test; a busy machine does not

_state: dict[str, int] = {}


def _init(offset: int) -> None:
    _state["offset"] = offset
    _state["inits"] = _state.get("inits", 0) + 1


def _job(x: int) -> tuple[int, int, int, int]:
    """What a worker saw: the job, its result, the offset its init set, and how often init ran in it."""
    if x < 0:
        raise ValueError(f"job {x} is negative")
    if x == 999:
        os._exit(3)  # a worker killed mid-job
    return x, x * x + _state["offset"], os.getpid(), _state["inits"]


def _teardown() -> None:
    _state["closed"] = True


@pytest.mark.parametrize("workers", [1, 3])
def test_every_job_runs_once_on_workers_set_up_once_and_ordered_comes_back_in_job_order(workers):
    jobs = list(range(10))
    ordered = list(map_jobs(_init, (7,), _job, jobs, workers, ordered=True))
    assert [r[0] for r in ordered] == jobs
    assert [r[1] for r in ordered] == [x * x + 7 for x in jobs]
    assert workers == 1 or all(r[3] == 1 for r in ordered)  # each process ran its init once
    assert len({r[2] for r in ordered}) <= workers
    if workers > 1:
        assert os.getpid() not in {r[2] for r in ordered}
    unordered = list(map_jobs(_init, (7,), _job, jobs, workers))
    assert sorted(r[:2] for r in unordered) == [r[:2] for r in ordered]


def test_in_process_runs_the_teardown_after_the_last_job():
    _state.pop("closed", None)
    assert [r[1] for r in map_jobs(_init, (0,), _job, [2, 3], 1, teardown=_teardown)] == [4, 9]
    assert _state.pop("closed")


@pytest.mark.parametrize("workers", [1, 2])
def test_a_jobs_error_is_raised_as_it_was_raised_in_the_worker(workers):
    with pytest.raises(ValueError, match="job -1 is negative") as e:
        list(map_jobs(_init, (0,), _job, [1, -1, 2], workers, ordered=True))
    if workers > 1:  # the worker's traceback comes with it
        assert isinstance(e.value.__cause__, WorkerError) and "_job" in str(e.value.__cause__)


def test_a_worker_that_dies_is_an_error_not_a_hang():
    with pytest.raises(WorkerError, match="died"):
        list(map_jobs(_init, (0,), _job, [1, 999, 2, 3], 2))


def test_an_unknown_backend_is_refused_by_name():
    with pytest.raises(ValueError, match="--backend"):
        check_backend("slurm")
    with pytest.raises(ValueError, match="--backend"):
        list(map_jobs(_init, (0,), _job, [1], 1, backend="slurm"))


# ---------------------------------------------------------------------------------------------
# Ray, on a local instance (RAY_ADDRESS=local), against local processes


def _env(**extra) -> dict:
    return {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(ROOT), **extra}


def _run(args: list[str], **env) -> subprocess.CompletedProcess:
    return subprocess.run([PY, *args], capture_output=True, text=True, env=_env(**env), cwd=ROOT, timeout=HANG)


def _episodes(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_hmer_eval_on_ray_gives_the_episodes_of_local_processes(tmp_path):
    pytest.importorskip("ray")
    common = ["-m", "hmer_data.eval.cli", "--method", "rule-based-fsm", "--episodes", "3", "--split", "tuning", "--no-progress"]
    local = _run([*common, "--workers", "1", "--out", str(tmp_path / "local")])
    assert local.returncode == 0, local.stderr[-3000:]
    ray = _run([*common, "--workers", "2", "--backend", "ray", "--out", str(tmp_path / "ray")], RAY_ADDRESS="local")
    assert ray.returncode == 0, ray.stderr[-3000:]
    a = _episodes(tmp_path / "local" / "episodes_rule-based-fsm.jsonl")
    b = _episodes(tmp_path / "ray" / "episodes_rule-based-fsm.jsonl")
    assert [e["seed"] for e in a] == list(range(TUNING.start, TUNING.start + 3))
    assert a == b
    assert (tmp_path / "local" / "metrics.json").read_text() == (tmp_path / "ray" / "metrics.json").read_text()


@pytest.mark.slow
def test_hmer_eval_subtasks_on_ray_gives_the_episodes_of_local_processes(tmp_path):
    pytest.importorskip("ray")
    common = ["-m", "hmer_data.eval.cli", "subtasks", "--methods", "rule-based", "--tasks", "pick", "place", "--episodes", "2"]
    common += ["--split", "tuning"]
    local = _run([*common, "--workers", "2", "--out", str(tmp_path / "local")])
    assert local.returncode == 0, local.stderr[-3000:]
    ray = _run([*common, "--workers", "2", "--backend", "ray", "--out", str(tmp_path / "ray")], RAY_ADDRESS="local")
    assert ray.returncode == 0, ray.stderr[-3000:]
    a = json.loads((tmp_path / "local" / "subtasks.json").read_text())
    b = json.loads((tmp_path / "ray" / "subtasks.json").read_text())
    assert len(a["results"]["rule-based"]) == 4 and a == b


_ROLLOUTS = """
import json, sys
from pathlib import Path
from hmer_data.dagger.loop import DaggerConfig, rollouts
out = {}
for backend, workers in (("local", 1), ("ray", 2)):
    cfg = DaggerConfig(dataset=(Path("unused"),), checkpoints=Path("pretrained"), out=Path(sys.argv[1]), experts=("pick", "place"),
                       episodes_per_round=2, workers=workers, backend=backend, progress=False)
    out[backend] = [e.summary() for e in rollouts(cfg, cfg.checkpoints, 1)]
print(json.dumps(out, default=str))
"""


@pytest.mark.slow
def test_dagger_rollouts_on_ray_are_the_rollouts_of_this_process(tmp_path):
    pytest.importorskip("ray")
    p = _run(["-c", _ROLLOUTS, str(tmp_path / "run")], RAY_ADDRESS="local")
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.splitlines()[-1])
    assert len(out["local"]) == 4 and out["ray"] == out["local"]
