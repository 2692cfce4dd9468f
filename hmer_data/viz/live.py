"""Log evaluation episodes into one Rerun recording while they run (``hmer-eval --rerun=FILE.rrd``).

Each logged episode has its own entity prefix, ``<method>/seed_<seed>``, under which the layout is
the replay's (``hmer_data/viz/log.py``): ``world/...``, ``camera/front`` (while the fork camera is
rendered), ``plots/state/*``, ``plots/action/*``, ``events``, plus ``world/planned_path``, the
rule-based navigator's path, logged each time it is (re)planned. Every episode starts at frame 0 of
the ``frame`` and ``time`` timelines, so at one instant the viewer shows the same moment of each
episode; the blueprint has one tab per episode. Poses come from the env's ``info["privileged"]``
(the viewer's ground truth; the planner does not read the cargo's). Under a perturbation
(``hmer-eval --perturb``) the header names it, and where it reaches the localisation,
``world/localisation`` draws where the forklift is believed to be and
``plots/localisation_error_m`` how far that is from where it is.

The logger only reads what the env and planner expose: an episode runs exactly as it would
without it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hmer_data.keys import ACTION_NAMES, EXPERTS, MANOEUVRES, NO_MANOEUVRE, OBS_IMAGE_FRONT, OBS_LIDAR, OBS_STATE, STATE_NAMES, Expert
from hmer_data.planner.runner import EpisodeResult, run_episode
from hmer_data.viz.log import EpisodeLogger, blueprint, log_static_scene

APPLICATION_ID = "hmer_eval"


def episode_prefix(method: str, seed: int) -> str:
    """Entity prefix of one evaluation episode."""
    return f"{method}/seed_{seed}"


def planner_event_level(event: str) -> str:
    """Text-log level of a planner event (``enter:<state>``, ``retry:<kind>``, ``failed:...``, ...)."""
    if event.startswith("abandoned"):
        return "ERROR"
    if event.startswith(("retry:", "failed:")):
        return "WARN"
    if event.startswith("enter:"):
        return "DEBUG"
    return "INFO"


def live_manoeuvre(planner: Any, expert: str | None) -> tuple[str, int, str] | None:
    """(expert, class index, name) of the acting skill's manoeuvre of this step, if it decided one."""
    k = getattr(planner, "manoeuvre", NO_MANOEUVRE)
    names = MANOEUVRES.get(Expert(expert), ()) if expert in EXPERTS else ()
    if not 0 <= k < len(names):
        return None
    return str(expert), int(k), names[k]


class LiveRecording:
    """One .rrd file for the episodes of ``episodes`` (method -> seeds to log), written as they run.

    ``runner(method)`` is what ``evaluate.run_method`` calls instead of ``run_episode``: it logs the
    listed seeds of that method and runs any other seed unlogged.
    """

    def __init__(self, path: Path, episodes: Mapping[str, Sequence[int]], trajectory_every: int | None = None):
        import rerun as rr

        self.path = Path(path)
        self.episodes = {m: list(s) for m, s in episodes.items()}
        self.trajectory_every = trajectory_every
        self.logged: list[tuple[str, int, int]] = []  # (method, seed, frames)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream(application_id=APPLICATION_ID, recording_id=f"hmer_eval_{self.path.stem}")
        tabs = [(episode_prefix(m, s), f"{m} seed {s}") for m, seeds in self.episodes.items() for s in seeds]
        self.rec.save(self.path, default_blueprint=blueprint(tabs))

    def runner(self, method: str) -> Callable[..., EpisodeResult]:
        def run(env: Any, planner: Any, seed: int) -> EpisodeResult:
            if seed in self.episodes.get(method, ()):
                return self.run_logged(method, env, planner, seed)
            return run_episode(env, planner, seed)

        return run

    def run_logged(self, method: str, env: Any, planner: Any, seed: int) -> EpisodeResult:
        """Run one episode with ``run_episode``, logging every step under ``<method>/seed_<seed>``."""
        base = env.unwrapped
        prefix = episode_prefix(method, seed)
        kwargs = {} if self.trajectory_every is None else {"trajectory_every": self.trajectory_every}
        log = EpisodeLogger(self.rec, prefix, fps=base.cfg.control_hz, lidar_max_range=base.cfg.lidar_max_range, **kwargs)
        log_static_scene(self.rec, prefix)
        perturb = base.cfg.perturb
        changed = ", ".join(f"{k} {v}" for k, v in perturb.changed().items())
        log.header(f"{method}, scenario seed {seed}" + (f", perturbed: {changed}" if changed else ""))
        nav = getattr(planner, "skills", {}).get(Expert.NAV)
        nav = getattr(nav, "pipeline", nav)  # the planner's path lives in the navigation pipeline
        plans: list[np.ndarray] | None = getattr(nav, "planned_paths", None)
        nav_events: list[str] | None = getattr(nav, "events", None)
        seen = {
            "plans": len(plans) if plans is not None else 0,
            "nav_events": len(nav_events) if nav_events is not None else 0,
            "planner_events": 0,
        }
        last: dict[str, Any] = {"expert": None, "collision": False, "frame": 0}

        def planner_events() -> list[tuple[str, str]]:
            events = planner.log.events[seen["planner_events"] :]
            seen["planner_events"] = len(planner.log.events)
            return [(planner_event_level(e), f"planner {e}") for _, e in events]

        def on_step(obs: dict[str, np.ndarray], action: np.ndarray, expert: str | None, info: dict[str, Any]) -> None:
            events = []
            if expert != last["expert"]:
                events.append(("INFO", f"expert {expert}"))
            events += planner_events()
            if nav_events is not None and len(nav_events) > seen["nav_events"]:
                events += [("WARN", f"nav {e}") for e in nav_events[seen["nav_events"] :]]
                seen["nav_events"] = len(nav_events)
            if info.get("collision") and not last["collision"]:
                events.append(("ERROR", "collision"))
            priv = info.get("privileged") or {}
            state = np.asarray(obs[OBS_STATE], dtype=np.float64)
            log.step(
                last["frame"],
                base_pose=priv.get("base_pose"),
                cargo_pose=priv.get("cargo_pose"),
                lidar=obs.get(OBS_LIDAR),
                state=dict(zip(STATE_NAMES, state.tolist(), strict=True)),
                action=dict(zip(ACTION_NAMES, np.asarray(action, dtype=np.float64).tolist(), strict=True)),
                image=obs[OBS_IMAGE_FRONT] if info.get("image_rendered") and OBS_IMAGE_FRONT in obs else None,
                events=events,
                manoeuvre=live_manoeuvre(planner, expert),
                localised_pose=(info.get("localisation") or {}).get("base_pose") if perturb.localisation else None,
            )
            if plans is not None and len(plans) > seen["plans"]:
                log.planned_path(plans[-1])
                seen["plans"] = len(plans)
            elif expert != Expert.NAV.value:
                log.planned_path(None)
            last.update(expert=expert, collision=bool(info.get("collision")), frame=last["frame"] + 1)

        result = run_episode(env, planner, seed, on_step=on_step)
        end = planner_events()
        if result.collision and not last["collision"]:
            end.append(("ERROR", "collision"))
        if result.success:
            end.append(("INFO", f"episode ends: success, cycle time {result.cycle_time_s:.1f} s, {result.steps} steps"))
        else:
            end.append(("ERROR", f"episode ends: {result.failure_reason} in {result.failure_phase}, {result.steps} steps"))
        log.finish(end)
        self.logged.append((method, seed, result.steps))
        return result

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
