"""Configurations of ``hmer-collect`` and its sub-commands (tyro turns each into a CLI)."""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal

from hmer_data.seeds import COLLECTION, check_span

DEFAULT_SHARD_SIZE = 50
DEFAULT_NAV_STARTS = 0.25


def reset_task_of(seed: int, nav_starts: float) -> str:
    """The env reset task of a collection seed: ``nav`` for the seeds a --nav-starts share picks, else ``full``.

    Which seeds depends on the seed alone (every run that uses a seed records the same trajectory):
    seed s starts in the aisles when floor((s + 1) * share) > floor(s * share), so any run of
    consecutive seeds holds the share to within one trajectory.
    """
    return "nav" if math.floor((seed + 1) * nav_starts) > math.floor(seed * nav_starts) else "full"


def default_shard_size(trajectories: int, workers: int) -> int:
    """Seeds per shard when --shard-size is not given: DEFAULT_SHARD_SIZE, or one worker's share of the request if smaller."""
    # A worker simulates its whole block before any of it is kept, so blocks much larger than the
    # request simulate seeds nobody needs: 4 trajectories in one block of 50 seeds took about 5 min
    # against 30 s in blocks of 2.
    return max(1, min(DEFAULT_SHARD_SIZE, -(-trajectories // workers)))


class ConfigError(ValueError):
    """A bad configuration value or an unusable output folder (reported as one line, exit 2)."""


class CollectError(RuntimeError):
    """The collection could not finish (reported as one line, exit 1).

    A worker failed, too few trajectories succeeded within the seed budget, or a re-simulation diverged.
    """


@dataclass
class CollectConfig:
    """Collect rule-based demonstrations into four LeRobot v3.0 datasets: OUT/nav, OUT/pick, OUT/place, OUT/full.

    The demonstrator (rule-based skills under the Semantic Task Planner) runs in
    hmer/ForkliftWarehouse-v0 on collection seeds SEED, SEED+1, ... until TRAJECTORIES trajectories
    succeeded: the first ones in seed order are kept, whatever the number of workers. Workers write
    shards of SHARD_SIZE seeds under OUT/shards/, each committed atomically; --resume re-collects only
    uncommitted shards. The shards are then merged into one dataset per phase (each file read and written once).

    Sub-commands: "hmer-collect render --run=OUT" adds camera images to full by re-simulation;
    "hmer-collect verify --run=OUT" checks the run (or a copy) against its record and SHA256SUMS;
    "hmer-collect push --run=OUT --namespace=USER" uploads the datasets to the Hugging Face Hub.
    """

    out: Path
    """Run folder; must not exist or be empty, unless --resume."""
    trajectories: int = 10
    """Number of successful trajectories to keep (the first ones in seed order)."""
    workers: int = 1
    """Parallel workers (processes, spawn context; 1 runs in this process)."""
    seed: int = COLLECTION.start
    """First collection seed; seeds SEED, SEED+1, ... are used in order (inside the collection range)."""
    planner: Literal["fsm", "sequential"] = "fsm"
    """fsm: rule-based-fsm (the planner with recovery, the default demonstrator); sequential: rule-based."""
    nav_starts: float = DEFAULT_NAV_STARTS
    """Share of trajectories that start where the nav sub-task does (anywhere in the aisles, at any
    heading: env.reset(options={"task": "nav"})) instead of at the dock; the rest of the task is the
    same. Which seeds: ``reset_task_of``; each frame's reset_task column says how its trajectory began."""
    keep_failures: bool = False
    """Also keep the failed trajectories among the seeds used (tagged trajectory_success=False)."""
    full_images: bool = False
    """Store the fork-camera image of every step in full (rendered at every step)."""
    shard_size: int | None = None
    """Seeds per shard: the unit of work of a worker and of crash safety (a crash loses at most the
    shards in progress). The final merge loads every shard's metadata (about a second each), so very
    small shards make long runs slow to merge. Default: min(50, ceil(TRAJECTORIES / WORKERS)); a
    --resume without it keeps the shard size of the run it continues."""
    resume: bool = False
    """Continue an interrupted run in OUT with the same settings: only uncommitted shards are re-collected."""
    backend: Literal["local", "ray"] = "local"
    """local: multiprocessing workers; ray: Ray actors (needs the [ray] extra; uses a running cluster or starts a local one)."""
    video: bool = False
    """Store camera frames as video (mp4) instead of lossless PNG images."""
    max_seeds: int | None = None
    """Give up (with an error) after this many seeds without enough successes; default max(100, 20 * trajectories)."""
    max_episode_steps: int = 2400
    """Env truncation (EnvConfig.max_episode_steps; the v0 default is 2400 steps = 240 s)."""
    namespace: str = "local"
    """repo_id namespace of the datasets: repo_id = NAMESPACE/<run folder name>_<dataset>."""
    progress: bool = True
    """Show a progress bar (on stderr; a line every 30 s when it is not a terminal)."""
    overlap_writes: Literal["auto", "on", "off"] = "auto"
    """on: write a finished shard in a background thread of its worker while the worker simulates
    the next one (MuJoCo, the renderer and the PNG/parquet encoders release the GIL). auto: on only
    where there are cores to spare beyond one per worker (on 2 cores with 2 workers the thread
    competes with the simulation: 1.36 against 1.20 s per trajectory, BENCHMARKS.md); the datasets
    are the same either way."""

    def overlaps_writes(self) -> bool:
        """``overlap_writes``, its default resolved on this machine."""
        if self.overlap_writes != "auto":
            return self.overlap_writes == "on"
        return (os.cpu_count() or 1) > self.workers
    writer: Literal["tables", "lerobot"] = "tables"
    """How shards are written. tables: each episode as one Arrow table, LeRobot's statistics computed
    vectorised (collect.table_writer); lerobot: LeRobot's own add_frame/save_episode, frame by frame,
    several times slower. The datasets hold the same values either way (tests); videos always go
    through LeRobot's writer."""

    def validate(self) -> None:
        if self.trajectories <= 0:
            raise ConfigError(f"--trajectories must be positive, got {self.trajectories}")
        if self.workers <= 0:
            raise ConfigError(f"--workers must be positive, got {self.workers}")
        if self.shard_size is not None and self.shard_size <= 0:
            raise ConfigError(f"--shard-size must be positive, got {self.shard_size}")
        if not 0.0 <= self.nav_starts <= 1.0:
            raise ConfigError(f"--nav-starts must be a share in [0, 1], got {self.nav_starts}")
        if self.max_episode_steps <= 0:
            raise ConfigError(f"--max-episode-steps must be positive, got {self.max_episode_steps}")
        if self.max_seeds is not None and self.max_seeds < self.trajectories:
            raise ConfigError(f"--max-seeds ({self.max_seeds}) must be at least --trajectories ({self.trajectories})")
        if self.seed not in COLLECTION:
            raise ConfigError(f"--seed {self.seed} is outside the collection seed range [{COLLECTION.start}, {COLLECTION.stop})")
        try:
            check_span(
                "collection", self.seed - COLLECTION.start, self.trajectories, f"--seed {self.seed} with --trajectories {self.trajectories}"
            )
        except ValueError as e:
            raise ConfigError(str(e)) from None
        if "/" in self.namespace or not self.namespace:
            raise ConfigError(f"--namespace must be a plain name, got {self.namespace!r}")

    def with_shard_size(self, previous: int | None = None) -> CollectConfig:
        """The config with a concrete shard size: --shard-size, else ``previous`` (the resumed run's), else the default."""
        if self.shard_size is not None:
            return self
        return replace(self, shard_size=previous or default_shard_size(self.trajectories, self.workers))

    @property
    def seed_limit(self) -> int:
        """One past the last seed this run may use."""
        budget = self.max_seeds if self.max_seeds is not None else max(100, 20 * self.trajectories)
        return min(COLLECTION.stop, self.seed + budget)

    @property
    def run_name(self) -> str:
        return self.out.resolve().name

    @property
    def repo_prefix(self) -> str:
        return f"{self.namespace}/{self.run_name}"

    def resolved(self) -> dict[str, Any]:
        d = asdict(self)
        d["out"] = str(self.out)
        d["planner_method"] = {"fsm": "rule-based-fsm", "sequential": "rule-based"}[self.planner]
        d["seed_limit"] = self.seed_limit
        return d

    def fingerprint(self) -> dict[str, Any]:
        """The settings that determine a shard's content: a resumed run must match them."""
        from hmer_data.envs.forklift_env import ENV_ID, ENV_VERSION
        from hmer_data.provenance import model_hash

        return {
            "seed": self.seed,
            "shard_size": self.shard_size,
            "planner": self.planner,
            "keep_failures": self.keep_failures,
            "nav_starts": self.nav_starts,
            "full_images": self.full_images,
            "video": self.video,
            "max_episode_steps": self.max_episode_steps,
            "env_id": ENV_ID,
            "env_version": ENV_VERSION,
            "model_hash": model_hash(),
            "features": self.features_hash(),
        }

    def features_hash(self) -> str:
        """SHA-256 of the four datasets' feature specs.

        A run recorded with other columns cannot be resumed into one dataset: LeRobot's merge needs
        every shard's features to agree.
        """
        import hashlib

        from hmer_data.collect.features import DATASETS, features_for

        specs = {name: features_for(name, images=self.full_images, video=self.video) for name in DATASETS}
        return hashlib.sha256(json.dumps(specs, sort_keys=True, default=str).encode()).hexdigest()[:16]


@dataclass
class RenderConfig:
    """Add camera images to a run's full dataset by re-simulation, into a new dataset RUN/NAME.

    Each trajectory is re-simulated from its seed and recorded actions and the camera rendered at
    every step; nothing is overwritten. The re-simulated low-dimensional observations are checked to equal the recorded ones exactly.
    """

    run: Path
    """Run folder written by hmer-collect (holds full/)."""
    name: str = "full_images"
    """Output dataset folder, RUN/NAME; must not exist."""
    height: int = 84
    """Camera image height [px] (the pick expert's is 84)."""
    width: int = 84
    """Camera image width [px]."""
    camera: str = "fork_cam"
    """MuJoCo camera to render (fork_cam: the pick expert's camera; overview: the whole warehouse)."""
    episodes: tuple[int, ...] | None = None
    """Episode indices of full to render (default: all)."""
    video: bool = False
    """Store the images as video (mp4) instead of lossless PNG."""
    check: bool = True
    """Fail if a re-simulated low-dimensional observation differs from the recorded one."""
    progress: bool = True
    """Show a progress bar (on stderr; a line every 30 s when it is not a terminal)."""

    def validate(self) -> None:
        if self.height <= 0 or self.width <= 0:
            raise ConfigError(f"image size must be positive, got {self.height}x{self.width}")
        if not self.name or "/" in self.name or self.name in ("nav", "pick", "place", "full", "shards"):
            raise ConfigError(f"--name must be a new folder name, got {self.name!r}")


@dataclass
class EnvStateConfig:
    """Copy a run's phase datasets with observation.environment_state added (runs collected before it was exported).

    LeRobot's ACT and Diffusion read only observation.state, observation.images.* and
    observation.environment_state; the copy's environment state is the rest of the expert's record,
    concatenated from the columns the dataset already holds. The source is not changed.
    """

    run: Path
    """Run folder written by hmer-collect (holds nav/, pick/, place/)."""
    out: Path
    """Where the copies go: OUT/<dataset>, each must not exist."""
    datasets: tuple[Literal["nav", "pick", "place"], ...] = ("nav", "pick", "place")
    """Which phase datasets to copy."""

    def validate(self) -> None:
        if not self.datasets or len(set(self.datasets)) != len(self.datasets):
            raise ConfigError("--datasets: one or more of nav, pick, place, each once")
        if self.out.resolve() == self.run.resolve():
            raise ConfigError("--out must differ from --run (the source is not changed)")
        for d in self.datasets:
            if not (self.run / d / "meta" / "info.json").is_file():
                raise ConfigError(f"{self.run / d} is not a dataset (no meta/info.json)")
            if (self.out / d).exists():
                raise ConfigError(f"{self.out / d} exists; choose a new --out")


@dataclass
class PushConfig:
    """Upload a run's datasets to the Hugging Face Hub with LeRobot's push_to_hub (needs a write token)."""

    run: Path
    """Run folder written by hmer-collect."""
    namespace: str
    """Hub user or organisation: each dataset goes to NAMESPACE/<run name>_<dataset>."""
    datasets: tuple[str, ...] = ("nav", "pick", "place", "full")
    """Which of the run's dataset folders to push (full_images too, if rendered)."""
    private: bool = False
    """Create private repositories."""
    license: str = "apache-2.0"
    """Licence of the datasets on the Hub (a Hub licence identifier)."""
    dry_run: bool = False
    """Upload nothing: write the exact files and cards a push would upload into OUT/<repo name>/, check
    them against the Hub's limits and load each back with LeRobotDataset (OUT/upload.json lists them)."""
    out: Path | None = None
    """Where --dry-run writes (default: a folder <run>-hub beside the run); nothing there is overwritten."""
