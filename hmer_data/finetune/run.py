"""``hmer-finetune``: PPO fine-tuning of BC experts (the paper's HMER) or training from scratch (HRL).

    hmer-finetune --checkpoints BC_DIR --experts nav pick place --tasks full --steps 200000 --out DIR

Each update collects ``--rollout-steps`` environment steps (all sub-environments together) with the
current experts, sampling, then updates every trained expert by PPO on its own transitions only
(``finetune.rollout``, ``finetune.ppo``). Every ``--eval-every`` steps the experts are saved to
``DIR/step-NNNNNNNN/<expert>/`` (the ``hmer-train-bc`` format: ``hmer-eval --checkpoints`` and
``hmer-finetune --checkpoints`` load it) and evaluated by their mode on fixed tuning seeds: the
full task under the planner (``hmer-eval``'s HBC runner) and each sub-task in ``--tasks`` alone
(``eval.subtasks``). The first evaluation is the starting point's (step 0). Each evaluation's
episodes are kept beside its checkpoint (``step-NNNNNNNN/tuning-full/episodes_hbc.jsonl``,
``step-NNNNNNNN/tuning-subtasks/subtasks.json``) for ``hmer-eval pair``.

Writes ``updates.csv`` (per update and expert: losses, KL, clip fraction, explained variance,
epochs done, returns), ``evals.csv`` (per evaluation and task: success and collisions; on the
full task also the cycle time over successes and the placement error) and ``curves.png`` (success
against environment steps),
``config.json`` (the resolved config and provenance) and ``resume.pt``. Episodes start afresh at
every evaluation, so ``--resume`` continues from the last one exactly as an uninterrupted run would.
"""

from __future__ import annotations

import copy
import functools
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hmer_data.dataset_io import read_info
from hmer_data.envs.task import RewardConfig
from hmer_data.finetune.actor import RolloutActor, merge, policy_spec
from hmer_data.finetune.pool import ActorPool
from hmer_data.finetune.ppo import PPOConfig, encoder_trained, make_optimizer, ppo_update, set_std
from hmer_data.finetune.rollout import FINETUNE_TASKS, Rollout
from hmer_data.keys import Expert
from hmer_data.policies.policy import ExpertPolicy, policy_config, resolve_device
from hmer_data.progress import progress
from hmer_data.provenance import changed_settings, provenance, refuse_nonempty
from hmer_data.seeds import COLLECTION, check_span, tuning_seeds
from hmer_data.tables import append_csv, read_csv, write_csv, write_text_atomic

EXPERTS = tuple(e.value for e in Expert)
TRAINING_SEEDS_START = COLLECTION.start + 500_000
"""PPO's scenarios: the collection range's upper half (demonstrations use its first seeds), never a
tuning or evaluation seed."""


RESUMABLE_CHANGES = ("steps", "resume", "progress", "force", "threads", "update_threads", "device", "eval_workers")
"""Settings a ``--resume`` may change: the length, and where and how fast it runs."""

PREDATES = {"ppo.actor_lr": None, "stats_from": None, "envs_per_process": 1}
"""What a run saved before an option ran with, where that is not the option's default: the actor
learned at ``lr`` before ``ppo.actor_lr`` existed."""

UPDATE_STATS = ("policy", "value", "entropy", "approx_kl", "clip_frac", "bc_kl", "epochs", "explained_variance", "actor_lr", "transitions")
"""The per-expert columns of ``updates.csv`` (``ppo.ppo_update``'s statistics)."""


class FinetuneError(ValueError):
    """Bad input to hmer-finetune (reported as a one-line error)."""


@dataclass
class FinetuneConfig:
    """PPO on the experts, warm-started from BC (HMER) or from scratch (HRL)."""

    out: Path
    """Output folder; refused if it exists and is not empty, unless --force or --resume."""
    checkpoints: Path | None = None
    """BC experts (``hmer-train-bc`` outputs: DIR/nav, DIR/pick, DIR/place) or a step folder of an
    earlier hmer-finetune run: the start of the experts PPO trains, and the experts that act in
    --tasks without being trained. Only the experts that act in --tasks are loaded. Not needed
    --from-scratch when PPO trains every expert that acts (then --stats-from normalises the inputs)."""
    stats_from: Path | None = None
    """From scratch: an hmer-collect run (or a folder of nav/, pick/, place/ datasets) whose
    meta/stats.json normalise the fresh networks' inputs, as hmer-train-bc's would. Default: the
    normalisation of the --checkpoints experts."""
    experts: tuple[str, ...] = EXPERTS
    """The experts PPO trains; the others act by their mode."""
    tasks: tuple[str, ...] = ("full",)
    """Where the experts act: full (the whole task under the Semantic Task Planner) and/or the
    sub-task resets nav, pick, place; sub-environment i runs tasks[i % len(tasks)]."""
    steps: int = 200_000
    """Environment steps in all (every sub-environment's steps count)."""
    envs: int = 2
    """Sub-environments in all (the paper used 32)."""
    envs_per_process: int = 1
    """Sub-environments each rollout process holds (--envs / this many processes): more than one
    batches their experts' decisions into one forward pass per expert (``finetune.broker``), for
    many sub-environments on few cores (what it saves: ``benchmarks/subenv_batching.py``)."""
    rollout_steps: int = 2048
    """Environment steps per update, all sub-environments together (paper Table I: batch 2048)."""
    from_scratch: bool = False
    """Fresh networks (the paper's HRL): no critic warm-up, actor ramp or KL anchor; value gradients train the encoder.
    Needs no --checkpoints when PPO trains every expert that acts: --stats-from RUN then gives the inputs' normalisation."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    rewards: RewardConfig = field(default_factory=RewardConfig)
    """The reward coefficients of the env the experts train in (each expert's own reward, paper Sec. III;
    ``envs.task.RewardConfig``). The evaluations measure success, collisions, cycle time and placement,
    not reward, so they do not depend on these."""
    handover_reward: float = 0.0
    """Paid to a trained expert's last step before it hands over to another expert under the planner:
    + when the next expert's phase completes (for the placer's phase, the episode succeeds), - when
    the planner recovers from it or the episode fails in it (``finetune.rollout``). 0: none, each
    expert's reward as the paper's. updates.csv's ``EXPERT_handover`` is the share that completed."""
    eval_every: int = 20_480
    """Environment steps between evaluations (and checkpoints; rounded up to whole updates)."""
    eval_episodes: int = 100
    """Tuning seeds per evaluated task. Every evaluation also chooses the checkpoint the run hands
    on (``selected.json``, see ``select_checkpoint``); 20 or 40 chose poorly (92.5% on 40 tuning
    episodes became 74.0% on the evaluation scenarios, docs/results.md)."""
    eval_workers: int = 2
    seed: int = 0
    threads: int = 1
    """Torch CPU threads of the learner while it also steps sub-environment 0 (as hmer-train-bc:
    one by default on a small shared machine)."""
    update_threads: int = 0
    """Torch CPU threads for the PPO updates; 0: one per rollout process (at most the machine's
    cores), the cores the rollout workers hold and leave idle while the learner updates."""
    device: str = "auto"
    """Where the PPO updates run: auto (cuda if available), cpu or cuda. Rollouts run on the CPU."""
    force: bool = False
    resume: bool = False
    """Continue the run in --out from its last evaluation (the same settings; --steps may grow)."""
    progress: bool = True

    def __post_init__(self) -> None:
        self.experts = tuple(self.experts)
        self.tasks = tuple(self.tasks)
        bad = [e for e in self.experts if e not in EXPERTS]
        if bad or not self.experts:
            raise FinetuneError(f"--experts must be some of {', '.join(EXPERTS)}, got {list(self.experts)}")
        bad = [t for t in self.tasks if t not in FINETUNE_TASKS]
        if bad or not self.tasks:
            raise FinetuneError(f"--tasks must be some of {', '.join(FINETUNE_TASKS)}, got {list(self.tasks)}")
        idle = set(self.experts) - set(self.acting)
        if idle:
            raise FinetuneError(f"--experts {sorted(idle)} never act in --tasks {list(self.tasks)}")
        untrained = [e for e in self.acting if e not in self.experts]
        if self.checkpoints is None and (not self.from_scratch or untrained):
            why = "the start of PPO from BC" if not self.from_scratch else f"the experts that act untrained ({', '.join(untrained)})"
            raise FinetuneError(f"--checkpoints is needed for {why}")
        if self.from_scratch and self.checkpoints is None and self.stats_from is None:
            raise FinetuneError("--from-scratch without --checkpoints needs --stats-from RUN (the inputs' normalisation)")
        if self.handover_reward < 0:
            raise FinetuneError(f"--handover-reward must be >= 0 (it is paid + or - by the outcome), got {self.handover_reward}")
        if self.update_threads < 0:
            raise FinetuneError("--update-threads must be 0 (one per sub-environment) or positive")
        if min(self.steps, self.envs, self.rollout_steps, self.eval_every, self.eval_episodes) <= 0:
            raise FinetuneError("--steps, --envs, --rollout-steps, --eval-every and --eval-episodes must be positive")
        if self.envs_per_process <= 0 or self.envs % self.envs_per_process:
            raise FinetuneError(f"--envs ({self.envs}) must be a multiple of --envs-per-process ({self.envs_per_process})")
        if self.rollout_steps % self.envs:
            raise FinetuneError(f"--rollout-steps ({self.rollout_steps}) must be a multiple of --envs ({self.envs})")
        runs = (COLLECTION.stop - TRAINING_SEEDS_START) // 100_000
        if not 0 <= self.seed < runs:
            raise FinetuneError(
                f"--seed {self.seed} would start PPO's scenarios outside the collection seed range [{COLLECTION.start}, {COLLECTION.stop}): give 0 to {runs - 1}"
            )
        try:
            check_span("tuning", 0, self.eval_episodes, f"--eval-episodes {self.eval_episodes}")
        except ValueError as e:
            raise FinetuneError(str(e)) from None
        if self.from_scratch:
            # No BC policy to protect or anchor to (the resolved config records these).
            # The actor at lr: its std starts at the fresh policy's, not at a warm start's 0.01.
            self.ppo = replace(
                self.ppo,
                critic_warmup_updates=0,
                actor_ramp_updates=0,
                value_grad_to_encoder=True,
                train_encoder=True,
                bc_kl_coef=0.0,
                actor_lr=None,
            )
        self._check_ppo()

    def _check_ppo(self) -> None:
        if self.ppo.learn not in ("all", "decisions", "decision-heads"):
            raise FinetuneError(f"--ppo.learn must be all, decisions or decision-heads, got {self.ppo.learn!r}")
        if self.from_scratch and self.ppo.learn != "all":
            raise FinetuneError(f"--from-scratch learns the whole decision: --ppo.learn {self.ppo.learn} needs a BC start")
        if self.ppo.actor_lr is not None and self.ppo.actor_lr < 0:
            raise FinetuneError(f"--ppo.actor-lr must be >= 0 (or None: --ppo.lr), got {self.ppo.actor_lr}")

    @property
    def acting(self) -> tuple[str, ...]:
        """The experts that act in --tasks, in EXPERTS order."""
        acts = {"nav": {"nav"}, "pick": {"pick"}, "place": {"place"}, "full": set(EXPERTS)}
        used = set().union(*(acts[t] for t in self.tasks))
        return tuple(e for e in EXPERTS if e in used)

    @property
    def updates_per_eval(self) -> int:
        return max(1, math.ceil(self.eval_every / self.rollout_steps))

    @property
    def total_updates(self) -> int:
        return max(1, math.ceil(self.steps / self.rollout_steps))


def load_start(cfg: FinetuneConfig) -> dict[str, ExpertPolicy]:
    """The experts that act in --tasks, as PPO starts: the BC checkpoints, or fresh networks with their statistics."""
    from hmer_data.policies.learned import load_policy

    fresh = set(cfg.experts) if cfg.from_scratch else set()
    try:
        loaded = {
            e: load_policy(cfg.checkpoints, e)
            for e in cfg.acting
            if cfg.checkpoints is not None and (e not in fresh or cfg.stats_from is None)
        }
    except (FileNotFoundError, ValueError) as e:  # none saved, a corrupt one (CheckpointError), another kind or contract
        raise FinetuneError(str(e)) from None
    if not cfg.from_scratch:
        for e in cfg.experts:
            set_std(loaded[e], cfg.ppo.init_std, cfg.ppo.min_std)
        return loaded
    torch.manual_seed(cfg.seed)
    out = {}
    for e in cfg.acting:
        if e not in fresh:
            out[e] = loaded[e]
            continue
        source = loaded.get(e)
        p = ExpertPolicy(policy_config(e, vector_embed=source.config.vector_embed if source is not None else None))
        if source is not None:
            p.set_normalisation(source.normalisation())
        else:
            try:
                p.set_normalisation(dataset_stats(cfg.stats_from, e))
            except (KeyError, ValueError) as err:  # statistics of other features, or of other shapes
                raise FinetuneError(
                    f"--stats-from {cfg.stats_from}: the {e} dataset's statistics do not fit a {e} policy ({err})"
                ) from None
        set_std(p, None, cfg.ppo.min_std)
        p.eval()
        out[e] = p
    return out


def dataset_stats(root: Path, expert: str) -> dict[str, Any]:
    """``ROOT/<expert>/meta/stats.json`` (or ``ROOT/meta/stats.json`` when ROOT is that dataset): what BC normalises by."""
    from hmer_data.dataset_io import unpack_stats

    for path in (Path(root) / expert / "meta" / "stats.json", Path(root) / "meta" / "stats.json"):
        if path.is_file():
            try:
                features = read_info(path.parent.parent)["features"]
                return unpack_stats(json.loads(path.read_text()), features)
            except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
                raise FinetuneError(
                    f"--stats-from {root}: {path.parent} is not a dataset's meta folder ({type(e).__name__}: {e})"
                ) from None
    raise FinetuneError(f"--stats-from {root}: no {expert}/meta/stats.json")


TUNING_FULL = "tuning-full"
"""The folder in a step's checkpoint that holds its full-task evaluation, episode by episode
(``episodes_hbc.jsonl``, as hmer-eval writes it): ``hmer-eval pair`` pairs two steps or two runs on it."""
TUNING_SUBTASKS = "tuning-subtasks"
"""The same for its sub-task evaluation (``subtasks.json``, as hmer-eval subtasks writes it)."""


def evaluate(step_dir: Path, cfg: FinetuneConfig) -> dict[str, float]:
    """Success of the experts (by their mode) on tuning seeds: the full task and each sub-task in --tasks.

    Every episode's record goes beside the checkpoint (``TUNING_FULL``, ``TUNING_SUBTASKS``), so
    that two evaluations can be paired on the same scenarios.
    """
    from hmer_data.eval import subtasks
    from hmer_data.eval.evaluate import run_method

    seeds = tuning_seeds(cfg.eval_episodes)
    out: dict[str, float] = {}
    if "full" in cfg.tasks:
        res = run_method("hbc", seeds, cfg.eval_workers, progress=False, checkpoints=str(step_dir))
        (step_dir / TUNING_FULL).mkdir(exist_ok=True)
        write_text_atomic(step_dir / TUNING_FULL / "episodes_hbc.jsonl", "".join(json.dumps(r.to_dict()) + "\n" for r in res))
        out["full"] = float(np.mean([r.success for r in res]))
        out["full_collision"] = float(np.mean([r.collision for r in res]))
        out["full_placement_cm"] = _mean_cm([rel for r in res for rel in r.releases])
        cycles = [r.cycle_time_s for r in res if r.success]
        out["full_cycle_time_s"] = float(np.mean(cycles)) if cycles else float("nan")  # over successes, as hmer-eval's
    sub = tuple(t for t in cfg.tasks if t != "full")
    if sub:
        res = subtasks.run("bc", seeds, str(step_dir), cfg.eval_workers, sub, show_progress=False)
        doc = {"split": "tuning", "episodes": cfg.eval_episodes, "results": {"bc": res}}
        (step_dir / TUNING_SUBTASKS).mkdir(exist_ok=True)
        write_text_atomic(step_dir / TUNING_SUBTASKS / "subtasks.json", json.dumps(doc, indent=2))
        for t in sub:
            rs = [r for r in res if r["task"] == t]
            out[t] = float(np.mean([r["success"] for r in rs]))
            out[f"{t}_collision"] = float(np.mean([r["collision"] for r in rs]))
            out[f"{t}_return"] = float(np.mean([r["return"] for r in rs]))  # a signal before any success
            if t == "place":
                out["place_placement_cm"] = _mean_cm([rel for r in rs for rel in r["releases"]])
    return out


SELECTION_RULE = (
    "the highest tuning success (the full task's where the run trains on it, else the mean over its sub-tasks); "
    "fewer collisions break a tie, then the earlier step"
)


def select_checkpoint(evals: list[dict[str, Any]], tasks: tuple[str, ...]) -> dict[str, Any]:
    """The evaluation whose checkpoint a run hands on, by ``SELECTION_RULE`` (fixed before any run's figures)."""
    full = "full" in tasks
    sub = [t for t in tasks if t != "full"]

    def key(r: dict[str, Any]) -> tuple[float, float, int]:
        success = float(r["full"]) if full else float(np.mean([float(r[t]) for t in sub]))
        collisions = float(r["full_collision"]) if full else float(np.mean([float(r[f"{t}_collision"]) for t in sub]))
        return (-success, collisions, int(r["step"]))

    best = min(evals, key=key)
    return {"step": int(best["step"]), "dir": f"step-{int(best['step']):08d}", "success": -key(best)[0], "collisions": key(best)[1]}


def _mean_cm(releases: list) -> float:
    """Mean placement error [cm] of set-downs in the slot (NaN without any)."""
    return float(np.mean([rel[0] for rel in releases])) if releases else float("nan")


def _save_step(step_dir: Path, policies: dict[str, ExpertPolicy], cfg: FinetuneConfig, step: int) -> None:
    tmp = step_dir.with_name(step_dir.name + ".tmp")
    if tmp.exists():
        import shutil

        shutil.rmtree(tmp)
    for e, p in policies.items():
        p.save(tmp / e, provenance=provenance({"finetune_step": step, "trained": e in cfg.experts, "source": str(cfg.checkpoints)}))
    tmp.rename(step_dir)


def _plot(evals: list[dict[str, Any]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    for t in FINETUNE_TASKS:
        if evals and t in evals[0]:
            ax.plot([r["step"] for r in evals], [100 * r[t] for r in evals], marker="o", label=t)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("success on tuning seeds [%]")
    ax.set_ylim(-2, 102)
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _truncate_updates(path: Path, updates: int) -> None:
    """Drop ``updates.csv`` rows of updates after the last checkpoint (a resumed run redoes them)."""
    if not path.exists():
        return
    rows = [r for r in read_csv(path) if int(r["update"]) < updates]
    if rows:
        write_csv(path, rows)
    else:
        path.unlink()


@dataclass
class Learners:
    """What the learner holds: the experts, PPO's copies of the trained ones, their optimisers, and how far it got.

    ``policies`` act (in the actors, and at every evaluation) and are saved; ``learners`` are what
    PPO updates (the same objects on the CPU, copies on a GPU, copied back after every update);
    ``references`` are the starting policies, frozen, for the KL anchor.
    """

    policies: dict[str, ExpertPolicy]
    learners: dict[str, ExpertPolicy]
    references: dict[str, ExpertPolicy]
    optimizers: dict[str, torch.optim.Optimizer]
    generator: torch.Generator
    update: int = 0
    step: int = 0
    evals: list[dict[str, Any]] = field(default_factory=list)

    @classmethod
    def start(cls, cfg: FinetuneConfig, device: torch.device) -> Learners:
        """The learner as PPO starts (``load_start``), its optimisers fresh."""
        policies = load_start(cfg)
        learners = {e: (copy.deepcopy(policies[e]).to(device) if device.type != "cpu" else policies[e]) for e in cfg.experts}
        # The starting policies, frozen (the same on --resume: load_start is deterministic).
        references = {e: copy.deepcopy(learners[e]).eval().requires_grad_(False) for e in cfg.experts} if cfg.ppo.bc_kl_coef > 0 else {}
        optimizers = {e: make_optimizer(learners[e], cfg.ppo) for e in cfg.experts}
        return cls(policies, learners, references, optimizers, torch.Generator().manual_seed(cfg.seed))

    def weights(self, experts: tuple[str, ...]) -> dict[str, dict[str, torch.Tensor]]:
        """The trained experts' weights as the actors load them (CPU tensors)."""
        return {e: {k: v.detach().cpu() for k, v in self.policies[e].state_dict().items()} for e in experts}

    def state_dict(self, experts: tuple[str, ...]) -> dict[str, Any]:
        """What ``resume.pt`` keeps of the learner (the actors' part is theirs: ``RolloutActor.resume_state``)."""
        return {
            "policies": {e: self.learners[e].state_dict() for e in experts},
            "optimizers": {e: self.optimizers[e].state_dict() for e in experts},
            "generator": self.generator.get_state(),
            "update": self.update,
            "step": self.step,
            "evals": self.evals,
        }

    def load_state_dict(self, state: dict[str, Any], experts: tuple[str, ...]) -> None:
        for e in experts:
            self.learners[e].load_state_dict(state["policies"][e])
            self.policies[e].load_state_dict(state["policies"][e])
            self.optimizers[e].load_state_dict(state["optimizers"][e])
        self.generator.set_state(state["generator"])
        self.update, self.step, self.evals = state["update"], state["step"], state["evals"]


def _prepare_out(cfg: FinetuneConfig) -> Path:
    """The output folder, checked (a --resume needs its resume.pt; a fresh run an empty folder); not made yet."""
    out = Path(cfg.out)
    if cfg.resume:
        if not (out / "resume.pt").is_file():
            raise FileNotFoundError(f"--resume: no {out / 'resume.pt'}")
    else:
        refuse_nonempty(out, cfg.force)
    return out


def _resume(cfg: FinetuneConfig, run: Learners, out: Path) -> list[dict[str, Any]]:
    """Continue the run in ``out``: the learner's state from its resume.pt; returns the actors' states."""
    state = torch.load(out / "resume.pt", weights_only=False)
    diff = changed_settings(state["config"]["config"], cfg, RESUMABLE_CHANGES, PREDATES)
    if diff:
        raise FinetuneError(
            f"--resume: the settings differ from the run in {out}: {', '.join(diff)} (only --steps and where it runs may change)"
        )
    run.load_state_dict(state, cfg.experts)
    _truncate_updates(out / "updates.csv", run.update)
    return state["actors"]


def _start_actors(cfg: FinetuneConfig, policies: dict[str, ExpertPolicy]) -> ActorPool:
    """One rollout actor per process, each with ``--envs-per-process`` sub-environments; sub-environment i runs tasks[i % len(tasks)]."""
    tasks = [cfg.tasks[i % len(cfg.tasks)] for i in range(cfg.envs)]
    spec = policy_spec(policies)
    seed_range = (TRAINING_SEEDS_START + 100_000 * cfg.seed, COLLECTION.stop)
    k = cfg.envs_per_process
    factories = [
        functools.partial(
            RolloutActor,
            p,
            cfg.envs,
            tuple(tasks[p * k : (p + 1) * k]),
            spec,
            cfg.experts,
            seed_range,
            1000 * cfg.seed,
            cfg.ppo.gamma,
            not encoder_trained(cfg.ppo),
            k,
            rewards=cfg.rewards,
            sample_continuous=cfg.ppo.learn == "all",
            handover=cfg.handover_reward,
        )  # fmt: skip
        for p in range(cfg.envs // k)
    ]
    return ActorPool(factories)


def _update_experts(rollout: Rollout, cfg: FinetuneConfig, run: Learners, device: torch.device) -> dict[str, Any]:
    """One PPO update of every trained expert on its own transitions of ``rollout`` (advantages: GAE per sub-environment); the CSV columns."""
    row: dict[str, Any] = {}
    for e in cfg.experts:
        learner = run.learners[e]
        batch = rollout.batch(e, learner, cfg.ppo.gamma, cfg.ppo.gae_lambda, device)
        stats = dict.fromkeys(UPDATE_STATS, float("nan"))
        if batch is not None:
            stats = ppo_update(learner, run.optimizers[e], batch, cfg.ppo, run.update, run.generator, run.references.get(e))
        if learner is not run.policies[e]:
            run.policies[e].load_state_dict(learner.state_dict())
        row.update({f"{e}_{k}": v for k, v in stats.items()})
        rets = [ep.returns[e] for ep in rollout.episodes if e in ep.returns]
        row[f"{e}_episode_return"] = float(np.mean(rets)) if rets else float("nan")
        if cfg.handover_reward:
            outcomes = rollout.handovers.get(e, [])
            row[f"{e}_handover"] = float(np.mean(outcomes)) if outcomes else float("nan")
    return row


def _checkpoint(out: Path, cfg: FinetuneConfig, run: Learners, pool: ActorPool, resolved: dict[str, Any]) -> None:
    """Save the experts at this step, evaluate them, choose the checkpoint to hand on, and write resume.pt."""
    step_dir = out / f"step-{run.step:08d}"
    if not step_dir.exists():
        _save_step(step_dir, run.policies, cfg, run.step)
    run.evals.append({"step": run.step, "update": run.update, **evaluate(step_dir, cfg)})
    write_csv(out / "evals.csv", run.evals)
    chosen = {**select_checkpoint(run.evals, cfg.tasks), "episodes": cfg.eval_episodes, "rule": SELECTION_RULE}
    (out / "selected.json").write_text(json.dumps(chosen, indent=2))
    _plot(run.evals, out / "curves.png", f"PPO {'from scratch' if cfg.from_scratch else 'from BC'}: {', '.join(cfg.experts)}")
    state = {"config": resolved, **run.state_dict(cfg.experts), "actors": pool.call("resume_state")}
    tmp = out / "resume.tmp"
    torch.save(state, tmp)
    tmp.replace(out / "resume.pt")


def finetune(cfg: FinetuneConfig) -> dict[str, Any]:
    """Run PPO as ``cfg`` says; returns the summary (also in ``DIR/summary.json``).

    Setup (the output folder, the learner, a resumed run's state), the rollout actors, then per
    update: a rollout in every sub-environment, each trained expert's advantages and PPO update on
    its own transitions, the new weights to the actors, one row of ``updates.csv``; every
    ``--eval-every`` steps a checkpoint, after which the episodes start afresh.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    import hmer_data.envs  # noqa: F401 - registers the env

    # -- setup
    out = _prepare_out(cfg)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    device = resolve_device(cfg.device)
    run = Learners.start(cfg, device)
    out.mkdir(parents=True, exist_ok=True)
    resolved = {"config": json.loads(json.dumps(asdict(cfg), default=str)), "provenance": provenance()}
    actor_states = _resume(cfg, run, out) if cfg.resume else None
    if not cfg.resume:
        (out / "config.json").write_text(json.dumps(resolved, indent=2, default=str))
    update_threads = cfg.update_threads or min(cfg.envs // cfg.envs_per_process, os.cpu_count() or 1)

    with _start_actors(cfg, run.policies) as pool:
        if actor_states is not None:
            pool.call_each("restore", [(s,) for s in actor_states])
        if not run.evals:
            _checkpoint(out, cfg, run, pool, resolved)  # the starting point's evaluation (step 0)
        bar = progress(cfg.total_updates * cfg.rollout_steps, desc="ppo", unit="step", disable=not cfg.progress, initial=run.step)
        t0 = time.perf_counter()
        pool.call("start")
        while run.update < cfg.total_updates:
            # -- rollout: every sub-environment steps rollout_steps / envs times, the trained experts sampling
            t_roll = time.perf_counter()
            rollout = merge(pool.call("collect", cfg.rollout_steps // cfg.envs))
            t_upd = time.perf_counter()
            run.step += rollout.env_steps
            row: dict[str, Any] = {"update": run.update, "step": run.step, "rollout_s": t_upd - t_roll}
            # -- advantages and the PPO update, with the cores the waiting actors leave idle
            rollout_threads = torch.get_num_threads()
            torch.set_num_threads(update_threads)
            row |= _update_experts(rollout, cfg, run, device)
            torch.set_num_threads(rollout_threads)
            pool.call("load_policies", run.weights(cfg.experts))
            # -- log
            row["update_s"] = time.perf_counter() - t_upd
            row["episodes"] = len(rollout.episodes)
            row["episode_success"] = float(np.mean([ep.success for ep in rollout.episodes])) if rollout.episodes else float("nan")
            append_csv(out / "updates.csv", row)
            run.update += 1
            bar.update(rollout.env_steps)
            bar.set_postfix(success=f"{row['episode_success']:.2f}", refresh=False)
            # -- checkpoint
            if run.update % cfg.updates_per_eval == 0 or run.update == cfg.total_updates:
                _checkpoint(out, cfg, run, pool, resolved)
                pool.call("start")  # episodes restart at every checkpoint (so --resume equals an uninterrupted run)
        bar.close()
    summary = {
        "steps": run.step,
        "updates": run.update,
        "evals": run.evals,
        "selected": select_checkpoint(run.evals, cfg.tasks),
        "train_s": time.perf_counter() - t0,
        "out": str(out),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    return summary
