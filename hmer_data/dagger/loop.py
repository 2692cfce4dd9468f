"""The DAgger loop: roll out, label, aggregate, retrain, evaluate; round after round, resumable.

    hmer-dagger --dataset RUN --checkpoints BC_DIR --experts nav pick place --rounds 5 --episodes-per-round 20 --out DIR

Round 0 is the BC experts given by ``--checkpoints``. Round k (1..K):

1. each chosen expert's learned skill runs on its sub-task resets (nav: ``nav`` and ``transport``
   episodes in turn; pick; place) from training seeds of the collection range that no
   demonstration uses, executing the demonstrator's action with probability
   ``beta * beta_decay ** (k - 1)`` and recording the demonstrator's label at every step
   (``rollout``); with ``--tasks full`` all experts run together on the full task under the
   planner instead, each stretch of one FSM state labelled for its expert;
2. the round's frames are written as LeRobot datasets, ``DIR/round-k/data/<expert>`` (``writer``),
   committed by an atomic rename: a round killed before it is simulated again on ``--resume``;
3. each expert is trained by BC on the demonstrations plus every round's frames so far
   (``hmer-train-bc --dataset RUN DIR/round-1/data ... --init DIR/round-(k-1)/<expert>/deployed``),
   into ``DIR/round-k/<expert>`` (resumable itself);
4. every expert is evaluated alone on its sub-tasks on fixed tuning seeds (``eval.subtasks``).

``DIR/curve.csv`` and ``DIR/curve.png`` hold the success per sub-task against the round and
against the labelled frames so far, beside the baseline's (``--baseline-checkpoints``, e.g. BC on
the whole collection, evaluated once on the same seeds). ``hmer-eval --method hbc --checkpoints
DIR/round-k`` runs any round's experts under the planner.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from hmer_data.envs import ENV_ID
from hmer_data.pool import check_backend, map_jobs
from hmer_data.progress import progress
from hmer_data.provenance import changed_settings, provenance, refuse_nonempty
from hmer_data.tables import write_csv, write_text_atomic

EXPERTS = ("nav", "pick", "place")
EXPERT_TASKS = {"nav": ("nav", "transport"), "pick": ("pick",), "place": ("place",)}
SEED_BASE = 500_000  # rollout seeds: collection range, far above any demonstration's seed
SEEDS_PER_RUN, SEEDS_PER_ROUND = 100_000, 1000  # --seed s rolls out from its own block, round k from its own sub-block
STATE_FILE = "dagger.json"


class DaggerError(Exception):
    """Bad input or a run that cannot be continued: a one-line error."""


@dataclass
class DaggerConfig:
    """Interactive imitation: the demonstrator labels the states the learned experts reach.

    Sub-command: `hmer-dagger curve` (every round of finished runs on more seeds; --help).
    """

    dataset: tuple[Path, ...]
    """The demonstrations: hmer-collect run folders (or phase datasets) the round-0 experts were trained on."""
    checkpoints: Path
    """The round-0 experts: a folder of hmer-train-bc outputs, CHECKPOINTS/{nav,pick,place}."""
    out: Path
    """Output folder; refused if it exists and is not empty, unless --resume or --force."""
    experts: tuple[Literal["nav", "pick", "place"], ...] = ("nav", "pick", "place")
    """Experts to improve; the others are carried into every round unchanged."""
    rounds: int = 5
    episodes_per_round: int = 20
    """Episodes per sub-task per round (nav runs as many nav as transport episodes)."""
    beta: float = 0.5
    """Probability that the demonstrator's action is executed in round 1."""
    beta_decay: float = 0.5
    """beta of round k = beta * beta_decay ** (k - 1)."""
    tasks: Literal["subtasks", "full"] = "subtasks"
    """Where the learners act: ``subtasks``, each expert on its own sub-task resets (nav: nav and
    transport in turn); ``full``, all experts together on the full task under the Semantic Task
    Planner (the HBC runtime), each labelled while it acts: the hand-overs the experts give each
    other, and the states after their own mistakes, become data too."""
    epochs: int = 5
    """BC epochs per round, continuing from the previous round's expert."""
    lr: float = 1e-3
    """BC learning rate of each round (hmer-train-bc's --lr)."""
    lr_schedule: Literal["constant", "cosine"] = "cosine"
    """hmer-train-bc's --lr-schedule for each round: ``cosine`` ends every round's few epochs at a
    small rate, so a round's expert (its last epoch, hmer-train-bc's --deploy) is not caught
    mid-jitter (see docs/results.md, DAgger)."""
    other_previous_share: float | None = None
    """hmer-train-bc's --other-previous-share for each round (default: the kind's)."""
    change_weight: float | None = None
    """hmer-train-bc's --change-weight for each round (default: the kind's)."""
    speed_share: float | None = None
    """hmer-train-bc's --speed-share for each round (default: the kind's)."""
    gap_share: float | None = None
    """hmer-train-bc's --gap-share for each round (default: the kind's)."""
    max_trajectories: int | None = None
    """Use only the first N trajectories of each --dataset (e.g. 100 demonstrations)."""
    eval_episodes: int = 20
    """Tuning seeds per sub-task for each round's evaluation (the curve)."""
    baseline_checkpoints: Path | None = None
    """Experts to draw beside the curve (e.g. BC on the whole collection), evaluated on the same seeds."""
    seed: int = 0
    workers: int = max(1, min(2, os.cpu_count() or 1))
    """Processes (or Ray actors) running the rollouts and evaluations in parallel."""
    backend: Literal["local", "ray"] = "local"
    """Where the workers run: ``local`` spawns processes here; ``ray`` runs them as Ray actors on the cluster at RAY_ADDRESS
    (``local``: a private instance; unset: a running local cluster, else a new one), as hmer-collect does. BC trains here."""
    threads: int = 1
    """Torch threads of BC (one: see hmer-train-bc)."""
    device: str = "auto"
    resume: bool = False
    force: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.dataset, (str, Path)):
            self.dataset = (Path(self.dataset),)
        self.dataset = tuple(Path(d) for d in self.dataset)
        if not self.dataset:
            raise DaggerError("--dataset: give the demonstrations' run folders")
        if not self.experts or len(set(self.experts)) != len(self.experts):
            raise DaggerError("--experts: one or more of nav, pick, place, each once")
        if self.rounds < 1 or self.episodes_per_round < 1 or self.epochs < 1 or self.eval_episodes < 1 or self.workers < 1:
            raise DaggerError("--rounds, --episodes-per-round, --epochs, --eval-episodes and --workers must be positive")
        if not 0.0 <= self.beta <= 1.0 or not 0.0 <= self.beta_decay <= 1.0:
            raise DaggerError("--beta and --beta-decay must lie in [0, 1]")
        try:
            check_backend(self.backend)
        except ValueError as e:
            raise DaggerError(str(e)) from None
        self._check_seeds()
        from hmer_data.policies.learned import policy_dir

        # Only the experts this run acts with: a placer can be improved before a navigator is trained.
        for c in [self.checkpoints] + ([self.baseline_checkpoints] if self.baseline_checkpoints else []):
            for kind in self.acting_experts():
                try:
                    policy_dir(c, kind)
                except FileNotFoundError as e:
                    raise DaggerError(str(e)) from None

    def acting_experts(self) -> tuple[str, ...]:
        """The experts the rollouts and evaluations load: the improved ones alone on their sub-tasks, all three on the full task."""
        return EXPERTS if self.tasks == "full" else tuple(e for e in EXPERTS if e in self.experts)

    def _check_seeds(self) -> None:
        from hmer_data.seeds import COLLECTION, check_span

        runs = (COLLECTION.stop - SEED_BASE) // SEEDS_PER_RUN
        if not 0 <= self.seed < runs:
            raise DaggerError(
                f"--seed {self.seed} would take the rollouts out of the collection seed range [{COLLECTION.start}, {COLLECTION.stop}): give 0 to {runs - 1}"
            )
        if self.episodes_per_round > SEEDS_PER_ROUND or self.rounds * SEEDS_PER_ROUND + self.episodes_per_round > SEEDS_PER_RUN:
            block = SEED_BASE + self.seed * SEEDS_PER_RUN
            raise DaggerError(
                f"--rounds {self.rounds} with --episodes-per-round {self.episodes_per_round} leave --seed {self.seed}'s rollout seeds "
                f"[{block}, {block + SEEDS_PER_RUN}) (at most {SEEDS_PER_ROUND} episodes per round, {SEEDS_PER_RUN // SEEDS_PER_ROUND - 1} rounds)"
            )
        try:
            check_span("tuning", 0, self.eval_episodes, f"--eval-episodes {self.eval_episodes}")
        except ValueError as e:
            raise DaggerError(str(e)) from None

    def beta_of(self, k: int) -> float:
        return beta_of_round(self.beta, self.beta_decay, k)

    def rollout_jobs(self, k: int) -> list[tuple[str, int, float, int, int]]:
        """(task, seed, beta, round, run seed) of every episode of round ``k``, in order."""
        seeds = self.rollout_seeds(k)
        if self.tasks == "full":
            return [("full", s, self.beta_of(k), k, self.seed) for s in seeds]
        jobs = []
        for e in self.experts:
            tasks = EXPERT_TASKS[e]
            jobs += [(tasks[i % len(tasks)], s, self.beta_of(k), k, self.seed) for i, s in enumerate(seeds)]
        return jobs

    def rollout_seeds(self, k: int) -> list[int]:
        return [SEED_BASE + self.seed * SEEDS_PER_RUN + k * SEEDS_PER_ROUND + i for i in range(self.episodes_per_round)]


def beta_of_round(beta: float, decay: float, k: int) -> float:
    """The probability that the demonstrator acts in round ``k`` (1, 2, ...)."""
    return beta * decay ** (k - 1)


# -- files ---------------------------------------------------------------------------------------------
def round_dir(out: Path, k: int) -> Path:
    return out / f"round-{k}"


def _write_json(path: Path, obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=1, default=str))


def _file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def saved_experts(ckpt: Path) -> tuple[str, ...]:
    """The experts with a saved policy in ``ckpt``."""
    from hmer_data.policies.learned import policy_dir

    def saved(kind: str) -> bool:
        try:
            policy_dir(ckpt, kind)
        except FileNotFoundError:
            return False
        return True

    return tuple(k for k in EXPERTS if saved(k))


def checkpoint_hashes(ckpt: Path) -> dict[str, str]:
    from hmer_data.policies.learned import policy_dir

    return {k: _file_hash(policy_dir(ckpt, k) / "model.safetensors") for k in saved_experts(ckpt)}


def dataset_fingerprints(datasets: tuple[Path, ...]) -> list[dict[str, Any]]:
    """What identifies each demonstration run: its collect.json fingerprint and counts, if it has one."""
    out = []
    for d in datasets:
        f = Path(d) / "collect.json"
        doc = json.loads(f.read_text()) if f.is_file() else {}
        out.append({"path": str(d), "fingerprint": doc.get("fingerprint"), "datasets": doc.get("summary", {}).get("datasets")})
    return out


def _copy_policy(src_ckpt: Path, kind: str, dst: Path) -> None:
    from hmer_data.policies.learned import policy_dir

    if not (dst / "best" / "model.safetensors").is_file():
        shutil.rmtree(dst, ignore_errors=True)
        shutil.copytree(policy_dir(src_ckpt, kind), dst / "best")


# -- workers -------------------------------------------------------------------------------------------
_w: dict[str, Any] = {}


def _init(checkpoints: str, experts: tuple[str, ...] = (), full: bool = True) -> None:
    """A rollout worker: the env, the learned skills (all three with ``full``, else ``experts`` alone) and the planners."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import gymnasium as gym
    import torch

    import hmer_data.envs  # noqa: F401
    from hmer_data.eval.methods import make_planner
    from hmer_data.keys import Expert
    from hmer_data.planner.fsm import PlannerConfig, SemanticTaskPlanner
    from hmer_data.policies.learned import LearnedSkill, learned_skills, load_policy

    torch.set_num_threads(1)
    env = gym.make(ENV_ID, camera=True)
    cfg = env.unwrapped.cfg
    if full:
        skills = learned_skills(checkpoints, cfg)
        hbc = SemanticTaskPlanner(skills, cfg, PlannerConfig(mode="fsm"))  # hmer-eval's hbc, on these skills
    else:
        skills = {Expert(e): LearnedSkill(Expert(e), load_policy(checkpoints, e), cfg) for e in experts}  # type: ignore[arg-type]
        hbc = None
    _w.update(env=env, skills=skills, handover=make_planner("rule-based-fsm", cfg), hbc=hbc, experts=experts)


def _close() -> None:
    _w.pop("env").close()


def _episode(job: tuple[str, int, float, int, int]) -> list:
    """The labelled episodes of one job: one for a sub-task, one per FSM segment of a full-task run."""
    from hmer_data.dagger.rollout import run_dagger_episode, run_dagger_full_episode
    from hmer_data.eval.subtasks import EXPERT_OF_SUBTASK

    task, seed, beta, k, run_seed = job
    if task == "full":
        rng = np.random.default_rng([run_seed, k, seed, 9])
        return run_dagger_full_episode(_w["env"], _w["hbc"], seed, beta, _w["experts"], rng)
    rng = np.random.default_rng([run_seed, k, seed, list(EXPERT_TASKS[EXPERT_OF_SUBTASK[task]]).index(task)])
    ep = run_dagger_episode(_w["env"], _w["skills"][EXPERT_OF_SUBTASK[task]], task, seed, beta, _w["handover"], rng)
    return [] if ep is None else [ep]


def rollouts(cfg: DaggerConfig, ckpt: Path, k: int) -> list:
    """Every episode of round ``k`` with the experts in ``ckpt``, in job order (deterministic)."""
    jobs = cfg.rollout_jobs(k)
    bar = progress(len(jobs), desc=f"dagger round {k}", unit="ep", disable=not cfg.progress)
    out: list = []
    init_args = (str(ckpt), cfg.experts, cfg.tasks == "full")
    for eps in map_jobs(_init, init_args, _episode, jobs, cfg.workers, cfg.backend, ordered=True, teardown=_close):
        out += eps
        bar.update(1)
    bar.close()
    return out


# -- the loop ------------------------------------------------------------------------------------------
def _eval_tasks(cfg: DaggerConfig) -> tuple[str, ...]:
    return tuple(t for e in cfg.experts for t in EXPERT_TASKS[e])


def evaluate_round(cfg: DaggerConfig, ckpt: Path) -> dict[str, Any]:
    from hmer_data.eval.subtasks import run, summarise
    from hmer_data.seeds import tuning_seeds

    results = run("bc", tuning_seeds(cfg.eval_episodes), str(ckpt), cfg.workers, _eval_tasks(cfg), cfg.progress, cfg.backend)
    return {"summary": summarise(results), "episodes": results}


def _collect_round(cfg: DaggerConfig, k: int, prev: Path, prov: dict[str, Any]) -> dict[str, Any]:
    from hmer_data.dagger.writer import write_round

    rd = round_dir(cfg.out, k)
    data = rd / "data"
    manifest = data / "round.json"
    if manifest.is_file():
        return json.loads(manifest.read_text())
    tmp = rd / ".data-tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.rmtree(data, ignore_errors=True)
    episodes = rollouts(cfg, prev, k)
    meta = {**prov, "round": k, "beta": cfg.beta_of(k), "acting_checkpoints": str(prev), "checkpoint_hashes": checkpoint_hashes(prev)}
    tmp.mkdir(parents=True)
    counts = write_round(tmp, "local/dagger", episodes, k, meta)
    doc = {**meta, "datasets": counts, "episodes": [e.summary() for e in episodes]}
    _write_json(tmp / "round.json", doc)
    os.replace(tmp, data)  # the round's data appear whole or not at all
    return doc


def _train_round(cfg: DaggerConfig, k: int, prev: Path, prov: dict[str, Any]) -> None:
    from hmer_data.train.bc import RESUME_FILE, BCConfig, train

    rd = round_dir(cfg.out, k)
    for e in EXPERTS:
        dst = rd / e
        if e not in cfg.experts:
            if e in saved_experts(prev):
                _copy_policy(prev, e, dst)
            continue
        if (dst / "summary.json").is_file():
            continue
        rounds = [round_dir(cfg.out, j) / "data" for j in range(1, k + 1) if (round_dir(cfg.out, j) / "data" / e).is_dir()]
        from hmer_data.policies.learned import policy_dir

        bc = BCConfig(
            dataset=(*cfg.dataset, *rounds),
            expert=e,
            out=dst,
            epochs=cfg.epochs,
            lr=cfg.lr,
            lr_schedule=cfg.lr_schedule,
            init=policy_dir(prev, e),
            other_previous_share=cfg.other_previous_share,
            change_weight=cfg.change_weight,
            speed_share=cfg.speed_share,
            gap_share=cfg.gap_share,
            max_trajectories=cfg.max_trajectories,
            seed=cfg.seed,
            threads=cfg.threads,
            device=cfg.device,
            progress=cfg.progress,
            resume=(dst / RESUME_FILE).is_file(),
            force=True,
        )
        train(
            bc, {"dagger": {**prov, "round": k, "beta": cfg.beta_of(k), "init_hash": _file_hash(policy_dir(prev, e) / "model.safetensors")}}
        )


def curve_rows(experts: tuple[str, ...], beta_of, states: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per round and sub-task: success (Wilson 95% interval) against round and labelled frames.

    ``states`` are rounds in order, each with its ``round``, the round's ``datasets`` counts (none
    for round 0) and ``eval.summary`` (``eval.subtasks.summarise``); ``beta_of(k)`` is round k's beta.
    """
    from hmer_data.eval.subtasks import EXPERT_OF_SUBTASK

    rows = []
    labelled = dict.fromkeys(experts, 0)
    for st in states:
        k = st["round"]
        for e in experts:
            labelled[e] += st.get("datasets", {}).get(e, {}).get("frames", 0)
        for task, s in st["eval"]["summary"].items():
            rows.append(
                {
                    "round": k,
                    "beta": beta_of(k) if k else 1.0,
                    "task": task,
                    "labelled_frames": labelled[EXPERT_OF_SUBTASK[task]],
                    "episodes": s["episodes"],
                    "success_rate": s["success_rate"],
                    "ci95_low": s["success_ci95"][0],
                    "ci95_high": s["success_ci95"][1],
                    "collision_rate": s["collision_rate"],
                }
            )
    return rows


def plot_curve(rows: list[dict[str, Any]], baseline: dict[str, Any] | None, path: Path, split: str = "tuning") -> None:
    """Success per sub-task against round and against labelled frames; dashed: the baseline's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    tasks = sorted({r["task"] for r in rows}, key=["nav", "transport", "pick", "place"].index)
    for i, task in enumerate(tasks):
        rs = [r for r in rows if r["task"] == task]
        color = f"C{i}"
        y = [100 * r["success_rate"] for r in rs]
        for ax, x in ((axes[0], [r["round"] for r in rs]), (axes[1], [r["labelled_frames"] for r in rs])):
            ax.plot(x, y, "o-", color=color, label=task)
            if "ci95_low" in rs[0]:
                ax.fill_between(x, [100 * r["ci95_low"] for r in rs], [100 * r["ci95_high"] for r in rs], color=color, alpha=0.12, lw=0)
        if baseline and task in baseline:
            for ax in axes:
                ax.axhline(100 * baseline[task]["success_rate"], color=color, ls="--", lw=1)
    axes[0].set_xlabel("DAgger round (0 = BC on the demonstrations)")
    axes[1].set_xlabel("labelled frames from the learners' own states")
    axes[0].set_ylabel(f"sub-task success on {split} seeds [%]")
    axes[0].legend(title="dashed: baseline" if baseline else None)
    # Zoom to where the points are (successes near the top would otherwise crowd into a sliver).
    lows = [r.get("ci95_low", r["success_rate"]) for r in rows] + [b["success_rate"] for b in (baseline or {}).values()]
    bottom = max(0.0, 10 * (int(100 * min(lows)) // 10) - 5) if lows else 0.0
    for ax in axes:
        ax.set_ylim(bottom - 3, 103)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_dagger(cfg: DaggerConfig) -> list[dict[str, Any]]:
    """Run (or continue) the loop; returns the curve's rows."""
    out = cfg.out
    state_file = out / STATE_FILE
    if cfg.resume:
        if not state_file.is_file():
            raise DaggerError(f"--resume: {out} holds no {STATE_FILE} of an hmer-dagger run")
        before = json.loads(state_file.read_text())["config"]
        # Runs from before these options trained every round without copies, every frame weighed alike.
        diff = changed_settings(
            before,
            cfg,
            ("rounds", "resume", "force", "progress", "workers", "backend", "threads", "device"),
            predates={"other_previous_share": 0.0, "change_weight": 1.0, "speed_share": 0.0, "gap_share": 0.0},
        )
        if diff:
            raise DaggerError(f"--resume with settings that differ from the run in {out}: {', '.join(diff)}")
    else:
        refuse_nonempty(out, cfg.force)
    out.mkdir(parents=True, exist_ok=True)
    prov = {"dagger_config": json.loads(json.dumps(asdict(cfg), default=str)), "demonstrations": dataset_fingerprints(cfg.dataset)}
    _write_json(state_file, {"config": asdict(cfg), "provenance": provenance(prov)})

    r0 = round_dir(out, 0)
    for e in saved_experts(cfg.checkpoints):
        _copy_policy(cfg.checkpoints, e, r0 / e)
    baseline = None
    if cfg.baseline_checkpoints is not None:
        bfile = out / "baseline.json"
        if not bfile.is_file():
            _write_json(bfile, {"checkpoints": str(cfg.baseline_checkpoints), **evaluate_round(cfg, cfg.baseline_checkpoints)})
        baseline = json.loads(bfile.read_text())["summary"]
    states = []
    for k in range(cfg.rounds + 1):
        rd = round_dir(out, k)
        done = rd / "round.json"
        if done.is_file():
            states.append(json.loads(done.read_text()))
            continue
        st: dict[str, Any] = {"round": k}
        if k > 0:
            prev = round_dir(out, k - 1)
            st.update(_collect_round(cfg, k, prev, prov))
            _train_round(cfg, k, prev, prov)
        st["round"] = k
        st["checkpoint_hashes"] = checkpoint_hashes(rd)
        st["eval"] = evaluate_round(cfg, rd)
        _write_json(done, st)
        states.append(st)
        rows = curve_rows(cfg.experts, cfg.beta_of, states)
        _write_curve(out, rows, baseline)
    rows = curve_rows(cfg.experts, cfg.beta_of, states)
    _write_curve(out, rows, baseline)
    select_rounds(cfg, rows)
    return rows


SELECTED = "selected"


def best_rounds(rows: list[dict[str, Any]], experts: tuple[str, ...]) -> dict[str, int]:
    """Each expert's round with the best success: the mean over its sub-tasks, a tie to the later round."""
    chosen: dict[str, int] = {}
    for e in experts:
        score: dict[int, list[float]] = {}
        for r in rows:
            if r["task"] in EXPERT_TASKS[e]:
                score.setdefault(r["round"], []).append(r["success_rate"])
        chosen[e] = max(score, key=lambda k: (sum(score[k]) / len(score[k]), k))
    return chosen


def write_selected(sel: Path, sources: dict[str, tuple[Path, int]], by: str) -> None:
    """Copy each expert's chosen round, ``sources[expert] = (run folder, round)``, into ``sel/<expert>``."""
    for e, (run, k) in sources.items():
        dst = sel / e
        marker = dst / "round.txt"
        if marker.is_file() and marker.read_text().strip() == f"{run} {k}":
            continue
        shutil.rmtree(dst, ignore_errors=True)
        _copy_policy(round_dir(run, k), e, dst)
        marker.write_text(f"{run} {k}\n")
    _write_json(sel / "selected.json", {"rounds": {e: {"run": str(r), "round": k} for e, (r, k) in sources.items()}, "by": by})


def select_rounds(cfg: DaggerConfig, rows: list[dict[str, Any]]) -> dict[str, int]:
    """Each expert's round with the best tuning success, copied to ``DIR/selected/<expert>``.

    A tie goes to the later round, trained on more data. DAgger returns the best of its policies on
    held-out seeds (Ross et al. 2011), and the last round is not always it. Experts not improved
    come from round 0; ``selected.json`` names every expert's round.
    """
    chosen = best_rounds(rows, cfg.experts)
    sources = {e: (cfg.out, chosen.get(e, 0)) for e in saved_experts(round_dir(cfg.out, 0))}
    write_selected(cfg.out / SELECTED, sources, f"success on {cfg.eval_episodes} tuning seeds per sub-task")
    return chosen


def _write_curve(out: Path, rows: list[dict[str, Any]], baseline: dict[str, Any] | None) -> None:
    write_csv(out / "curve.csv", rows)
    plot_curve(rows, baseline, out / "curve.png")
