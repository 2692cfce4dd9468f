"""``hmer-eval``: methods x seeded scenarios -> metrics.json, table.md, placement and cycle-time CDFs, config.

    hmer-eval --method hbc --checkpoints BC_DIR --episodes 500 [--workers W] [--backend local|ray] --out DIR
    hmer-eval subtasks --checkpoints BC_DIR --episodes 50 --out DIR    # each expert alone on its sub-task resets
    hmer-eval pair A B                                                 # two evaluations of the same scenarios, paired
    hmer-eval robustness --method hbc --checkpoints BC_DIR --out DIR   # methods across perturbation axes and levels

Bad input gets a one-line error and exit status 2.
"""

from __future__ import annotations

import json
import logging
import os
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro

from hmer_data.command_line import parse, run_command, sub_command
from hmer_data.envs.perturb import Perturbation, parse_levels, perturbation
from hmer_data.eval import evaluate, report
from hmer_data.eval.methods import AVAILABLE, LEARNED
from hmer_data.pool import check_backend
from hmer_data.provenance import changed_settings, provenance, refuse_nonempty
from hmer_data.seeds import check_span, evaluation_seeds, tuning_seeds

logger = logging.getLogger("hmer-eval")


@dataclass
class EvalConfig:
    """Evaluate methods on the same seeded evaluation scenarios (full task, v0 defaults).

    Sub-commands: `hmer-eval subtasks` (each expert alone on its sub-task resets), `hmer-eval pair`
    (two evaluations of the same scenarios, paired) and `hmer-eval robustness` (methods across
    perturbation axes and levels); each takes --help.
    """

    method: Annotated[list[str], tyro.conf.arg(aliases=["-m"])] = field(default_factory=lambda: ["rule-based-fsm"])
    """One or more methods: rule-based (sequential heuristics, the paper's row), rule-based-fsm (heuristics under the
    planner), hbc (BC experts under the planner), flat-bc (one BC policy over all sensors, no planner), hmer (PPO-fine-tuned
    experts under the planner), hrl (experts trained by PPO from scratch, under the planner), seq-hybrid (fine-tuned
    experts in the fixed sequence, no recovery)."""
    checkpoints: Path | None = None
    """The learned methods' experts: hbc, flat-bc: hmer-train-bc outputs (DIR/{nav,pick,place}/deployed, DIR/flat/deployed; best/ where there is none);
    hmer, hrl, seq-hybrid: a step folder of hmer-finetune (DIR/step-N)."""
    checkpoints_of: dict[str, Path] = field(default_factory=dict)
    """Per-method folders overriding --checkpoints, to compare learned methods on the same scenarios:
    `--checkpoints-of hbc BC_DIR hmer FT_DIR/step-N`."""
    episodes: int = 500
    """Scenarios per method (the paper uses 500)."""
    seed: int = 0
    """Offset into the shipped evaluation scenario list (disjoint from collection and tuning seeds)."""
    split: str = "evaluation"
    """Which scenarios: "evaluation" (report these) or "tuning" (for tuning skills and hyper-parameters)."""
    out: Path = Path("reports/eval")
    """Output folder; refused if it exists and is not empty, unless --force."""
    workers: int = max(1, min(2, os.cpu_count() or 1))
    """Processes (or Ray actors) running episodes in parallel."""
    backend: Literal["local", "ray"] = "local"
    """Where the workers run: ``local`` spawns processes here; ``ray`` runs them as Ray actors on the cluster at RAY_ADDRESS
    (``local``: a private instance; unset: a running local cluster, else a new one), as hmer-collect does."""
    force: bool = False
    """Allow writing into a non-empty output folder (existing files with the same names are replaced)."""
    resume: bool = False
    """Continue the evaluation in --out (the same settings): the episodes it finished are kept, only the others run.
    Every finished episode is in `episodes_<method>.jsonl.partial` until its method is complete."""
    progress: bool = True
    """Show a progress bar."""
    rerun: Path | None = None
    """Also log the first --rerun-episodes episodes of each method, as they run, into this Rerun recording (.rrd; open it
    with `rerun FILE.rrd`). Runs every episode in this process (as --workers=1)."""
    rerun_episodes: int = 3
    """Episodes per method logged by --rerun (the first scenarios)."""
    perturb: list[str] = field(default_factory=list)
    """Conditions beyond training, as AXIS=LEVEL (levels 1 to 3; several axes combine), or `moderate` (every axis at
    level 1): localisation-noise, localisation-drift, lidar-noise, lidar-dropout, camera-noise, camera-darkness,
    camera-blur, pose-noise, floor-friction, load-mass, obstacles, obstacle-speed, pallet-offset, latency
    (`hmer_data.envs.perturb.AXES` holds each level's settings). Applied in the env and its sensors, the same for every
    method; the scenarios are the unperturbed ones, so results pair with an unperturbed evaluation seed by seed."""

    def env_perturbation(self) -> Perturbation:
        """The env's ``Perturbation`` of ``--perturb`` (none when it is empty)."""
        return perturbation(parse_levels(self.perturb))

    def checkpoints_for(self, method: str) -> Path | None:
        return self.checkpoints_of.get(method, self.checkpoints)

    def check_checkpoints(self) -> None:
        """Every learned method's experts there and readable, before any worker starts.

        One missing in a worker would surface only as a hang; a missing or corrupt one is a ValueError
        naming its folder or file. Checked after parsing, not in ``__post_init__``, so that the command
        reports it in one line.
        """
        from hmer_data.policies.learned import policy_dir

        for m in [m for m in self.method if m in LEARNED]:
            for kind in ("flat",) if m == "flat-bc" else ("nav", "pick", "place"):
                try:
                    policy_dir(self.checkpoints_for(m), kind)
                except FileNotFoundError as e:
                    raise ValueError(str(e)) from None

    def __post_init__(self) -> None:
        for m in self.method:
            if m not in AVAILABLE:
                raise ValueError(f"unknown method {m!r}; available: {', '.join(AVAILABLE)}")
        unknown = set(self.checkpoints_of) - set(self.method)
        if unknown:
            raise ValueError(f"--checkpoints-of names methods not in --method: {sorted(unknown)}")
        for m in [m for m in self.method if m in LEARNED]:
            if self.checkpoints_for(m) is None:
                raise ValueError(f"{m} needs --checkpoints (or --checkpoints-of {m} DIR)")
        if len(set(self.method)) != len(self.method):
            raise ValueError("each method once")
        if self.split not in ("evaluation", "tuning"):
            raise ValueError(f"--split must be 'evaluation' or 'tuning', got {self.split!r}")
        if self.episodes <= 0:
            raise ValueError("--episodes must be positive")
        check_span(self.split, self.seed, self.episodes, f"--seed {self.seed} with --episodes {self.episodes}")
        if self.workers <= 0:
            raise ValueError("--workers must be positive")
        check_backend(self.backend)
        if self.rerun is not None and self.backend != "local":
            raise ValueError("--rerun runs every episode in this process: it takes --backend local")
        if self.rerun_episodes <= 0:
            raise ValueError("--rerun-episodes must be positive")
        self.env_perturbation()  # an unknown axis or level is refused before anything runs


RESUMABLE_CHANGES = ("workers", "backend", "progress", "resume", "force", "rerun", "rerun_episodes")
"""Settings a resumed evaluation may change: they decide how its episodes run, not which or what they are."""
PARTIAL = ".partial"


def _check_resumable(cfg: EvalConfig) -> None:
    path = cfg.out / "config.json"
    if not path.is_file():
        raise ValueError(f"--resume: {cfg.out} holds no config.json of an hmer-eval run")
    diff = changed_settings(json.loads(path.read_text())["config"], cfg, free=RESUMABLE_CHANGES)
    if diff:
        raise ValueError(f"--resume with settings that differ from the evaluation in {cfg.out}: {', '.join(diff)}")


def _finished(path: Path) -> list[evaluate.EpisodeResult]:
    """The episodes of a (partial) episodes file; a last line cut short by an interruption is left out."""
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(evaluate.episode_result(json.loads(line)))
        except (ValueError, TypeError, KeyError):
            break
    return out


def run(cfg: EvalConfig) -> dict:
    cfg.check_checkpoints()
    out = cfg.out
    if cfg.resume:
        _check_resumable(cfg)
    else:
        refuse_nonempty(out, cfg.force)
    out.mkdir(parents=True, exist_ok=True)
    seeds = (evaluation_seeds if cfg.split == "evaluation" else tuning_seeds)(cfg.episodes, cfg.seed)
    perturb = cfg.env_perturbation()
    perturbed = {"levels": parse_levels(cfg.perturb), "settings": perturb.changed()}
    env_kwargs = {"perturb": perturb} if perturb.active else {}
    if not cfg.resume:
        (out / "config.json").write_text(
            json.dumps(
                {
                    "config": asdict(cfg) | {"out": str(cfg.out)},
                    "seeds": [seeds[0], seeds[-1]],
                    "perturbation": perturbed,
                    "provenance": provenance(),
                },
                indent=2,
                default=str,
            )
        )

    live = None
    if cfg.rerun is not None:
        from hmer_data.viz.live import LiveRecording

        live = LiveRecording(cfg.rerun, {m: seeds[: cfg.rerun_episodes] for m in cfg.method})
    results = {}
    try:
        for m in cfg.method:
            final, partial = out / f"episodes_{m}.jsonl", out / f"episodes_{m}.jsonl{PARTIAL}"
            done = (_finished(final) or _finished(partial)) if cfg.resume else []
            # What is done so far (without a line cut short), then each episode as it ends.
            tmp = partial.with_name(partial.name + ".tmp")
            tmp.write_text("".join(json.dumps(r.to_dict()) + "\n" for r in done))
            os.replace(tmp, partial)
            with open(partial, "a") as f:

                def keep(record: dict, f=f) -> None:
                    f.write(json.dumps(record) + "\n")
                    f.flush()

                results[m] = evaluate.run_method(
                    m,
                    seeds,
                    cfg.workers,
                    env_kwargs=env_kwargs,
                    progress=cfg.progress,
                    checkpoints=None if cfg.checkpoints_for(m) is None else str(cfg.checkpoints_for(m)),
                    runner=None if live is None else live.runner(m),
                    backend=cfg.backend,
                    on_result=keep,
                    done=done,
                )
            tmp = final.with_name(final.name + ".tmp")
            tmp.write_text("".join(json.dumps(r.to_dict()) + "\n" for r in results[m]))
            os.replace(tmp, final)
            partial.unlink()
    finally:
        if live is not None:
            live.close()
            logger.info("wrote %s (%d episodes logged)", cfg.rerun, len(live.logged))
    metrics = {m: evaluate.aggregate(r) for m, r in results.items()}
    paired = []
    for i, a in enumerate(cfg.method):
        for b in cfg.method[i + 1 :]:
            p = evaluate.paired_comparison(results[a], results[b])
            p.update(
                first=a,
                second=b,
                second_fixed=evaluate.fixed_by_second(results[a], results[b]),
                first_fixed=evaluate.fixed_by_second(results[b], results[a]),
            )
            paired.append(p)

    doc = metrics[cfg.method[0]] if len(cfg.method) == 1 else {"methods": metrics, "paired": paired}
    if len(cfg.method) == 1:
        doc = {"method": cfg.method[0], **doc}
    doc["perturbation"] = perturbed
    (out / "metrics.json").write_text(json.dumps(doc, indent=2))
    table = report.table_markdown(metrics, paired)
    if perturb.active:
        levels = ", ".join(f"{a}={lv}" for a, lv in perturbed["levels"].items())
        table = f"Perturbed ({levels}): {', '.join(f'{k} {v}' for k, v in perturbed['settings'].items())}\n\n{table}"
    (out / "table.md").write_text(table)
    report.placement_cdf({m: [rel[0] for r in rs for rel in r.releases] for m, rs in results.items()}, out / "placement_cdf.png")
    report.cycle_time_cdf({m: [r.cycle_time_s for r in rs] for m, rs in results.items()}, out / "cycle_time_cdf.png")
    logger.info("wrote %s", out)
    print(table)
    return doc


PROG = "hmer-eval"
SUBCOMMANDS = {"subtasks": "hmer_data.eval.subtasks", "pair": "hmer_data.eval.pair", "robustness": "hmer_data.eval.robustness"}
"""``hmer-eval NAME ...``: the module whose ``main`` serves each sub-command."""


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    status = sub_command(args, SUBCOMMANDS)
    if status is not None:
        return status
    return run_command(PROG, args, lambda a: run(parse(EvalConfig, a, PROG)), log_level=logging.INFO)


if __name__ == "__main__":
    sys.exit(main())
