"""Dataset cards (README.md) and provenance records (meta/hmer_provenance.json) of collected datasets."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from hmer_data.collect.features import (
    ATTEMPT,
    BASE_POSE_NAMES,
    CARGO_POSE_NAMES,
    DATASETS,
    EXPERT_INDEX,
    FPS,
    FSM_STATE,
    FSM_STATES,
    FULL_FRAME_INDEX,
    FULL_INDEX,
    IMAGE_RENDERED,
    NEXT_DONE,
    NEXT_EXPERT_REWARDS,
    NEXT_REWARD,
    NEXT_SUCCESS,
    PRIV_BASE_POSE,
    PRIV_CARGO_POSE,
    RECOVERY,
    RESET_TASK,
    RESET_TASKS,
    SEED,
    SEGMENT_INDEX,
    SEGMENT_OUTCOME,
    SEGMENT_OUTCOMES,
    TASK_STRINGS,
    TRAJECTORY_INDEX,
    TRAJECTORY_SUCCESS,
    with_packed_features,
)
from hmer_data.dataset_io import (
    PROVENANCE_FILE,
    packed_keys,
    read_info,
)
from hmer_data.keys import (
    ACTION,
    ACTION_MEANING,
    CLEARANCE_MEANING,
    EXPERTS,
    GOAL_MEANING,
    MANOEUVRE,
    NAV_GOAL_MEANING,
    NAV_MANOEUVRE_MEANING,
    OBS_CLEARANCE,
    OBS_ENV_STATE,
    OBS_GOAL,
    OBS_IMAGE_FRONT,
    OBS_LIDAR,
    OBS_LIDAR_DYNAMIC,
    OBS_NAV_GOAL,
    OBS_OBSTACLES,
    OBS_PATH,
    OBS_PLACE_MEMORY,
    OBS_POSE_ERROR,
    OBS_POSE_ERROR_FILTERED,
    OBS_PREV_MANOEUVRE,
    OBS_STATE,
    OBS_TARGET,
    OBSTACLE_MEANING,
    PATH_MEANING,
    PICK_MANOEUVRE_MEANING,
    PLACE_MEMORY_MEANING,
    POSE_ERROR_MEANING,
    STATE_MEANING,
    STATE_NAMES,
    TARGET_MEANING,
)

LICENSE = "apache-2.0"
PAPER = (
    "Y. Chen, B. Huang, F. Guo and K. Song, \"Heterogeneous Multi-Expert Reinforcement Learning for Long-Horizon "
    "Multi-Goal Tasks in Autonomous Forklifts\" (the method these demonstrations reproduce)"
)
CITATION_BIBTEX = """@misc{chen_hmer_forklifts,
  title  = {Heterogeneous Multi-Expert Reinforcement Learning for Long-Horizon Multi-Goal Tasks in Autonomous Forklifts},
  author = {Chen, Yun and Huang, Bowei and Guo, Fan and Song, Kang},
  note   = {IEEE journal manuscript}
}"""

# Units and meanings of the named indices (the card's feature table): hmer_data.keys says them, once.
NAME_UNITS: dict[str, dict[str, str]] = {
    OBS_STATE: STATE_MEANING,
    OBS_GOAL: GOAL_MEANING,
    OBS_POSE_ERROR: POSE_ERROR_MEANING,
    OBS_POSE_ERROR_FILTERED: POSE_ERROR_MEANING,
    OBS_PATH: PATH_MEANING,
    OBS_NAV_GOAL: NAV_GOAL_MEANING,
    OBS_CLEARANCE: CLEARANCE_MEANING,
    OBS_OBSTACLES: OBSTACLE_MEANING,
    OBS_PLACE_MEMORY: PLACE_MEMORY_MEANING,
    OBS_TARGET: TARGET_MEANING,
    ACTION: ACTION_MEANING,
    PRIV_BASE_POSE: {"x": "world x [m]", "y": "world y [m]", "yaw": "world heading [rad]"},
    PRIV_CARGO_POSE: {
        "x": "pallet world x [m]",
        "y": "pallet world y [m]",
        "z": "pallet world z [m]",
        "qw": "pallet orientation, unit quaternion (w, x, y, z)",
        "qx": "",
        "qy": "",
        "qz": "",
    },
}
# The manoeuvres' classes (nav's and pick's names differ, so one table serves both experts).
NAME_UNITS[MANOEUVRE] = {
    **{n: f"nav: {t}" for n, t in NAV_MANOEUVRE_MEANING.items()},
    **{n: f"pick: {t}" for n, t in PICK_MANOEUVRE_MEANING.items()},
}
NAME_UNITS[OBS_PREV_MANOEUVRE] = NAME_UNITS[MANOEUVRE]
assert tuple(NAME_UNITS[PRIV_BASE_POSE]) == BASE_POSE_NAMES and tuple(NAME_UNITS[PRIV_CARGO_POSE]) == CARGO_POSE_NAMES

FEATURE_DOCS = {
    OBS_LIDAR: "LiDAR ranges [m], beam k at k degrees CCW from forward; max range 12 m when nothing is hit",
    OBS_IMAGE_FRONT: "fork camera RGB (uint8); all zeros on steps where the camera was not rendered (see camera_rendered)",
    OBS_STATE: "ego state",
    OBS_GOAL: "the current stage's target in the body frame (pick-zone approach pose, then the slot approach pose)",
    OBS_POSE_ERROR: "perceived 6-DoF pose error of the carried load to the slot, plus a valid flag",
    OBS_LIDAR_DYNAMIC: "the LiDAR scan with the static map's returns removed (12 m there): the moving obstacles, "
    "from the localised pose and the map",
    OBS_PATH: "the planner's A* path ahead on the static map, in the truck's frame at the drive axle (re-planned by the planner)",
    OBS_NAV_GOAL: "the planner's navigation goal in the truck's frame at the drive axle",
    OBS_CLEARANCE: "the static map's free space around the drive axle",
    OBS_OBSTACLES: "gaps to the moving obstacles (from lidar_dynamic) where the navigator would meet them: ahead, around it, behind",
    OBS_PREV_MANOEUVRE: "the manoeuvre the acting controller chose at the previous step (one-hot; the expert's first "
    "manoeuvre after each hand-over): the demonstrator's own here, a learner's own output when it acts. Never the "
    "current step's decision",
    MANOEUVRE: "the expert's manoeuvre of this step (class index into `names`): its discrete decision, chosen by the "
    "demonstrator from the record with hysteresis on previous_manoeuvre; a learned expert predicts it beside `action`. "
    "-1 on the planner's recovery motions",
    OBS_POSE_ERROR_FILTERED: "the pose error low-pass filtered while the load is on the forks (zeros otherwise)",
    OBS_PLACE_MEMORY: "what the placer remembers: distance backed out since the release",
    OBS_TARGET: "the perceived pallet (camera bearing + LiDAR face fit, averaged on the map) relative to the seated pose",
    OBS_ENV_STATE: "the record's other fields (neither ego state nor image nor previous manoeuvre) concatenated, each entry "
    "named `<field>.<name>`, stored only here: what LeRobot's ACT and Diffusion read besides observation.state and the images",
    ACTION: "normalised action the env executed",
    NEXT_REWARD: "reward of this step's result",
    NEXT_EXPERT_REWARDS: "all three experts' rewards of this step's result (info['rewards'])",
    NEXT_DONE: "last step of the episode",
    NEXT_SUCCESS: "this step's result is a success",
    TRAJECTORY_INDEX: "source trajectory = episode_index in full",
    SEED: "env seed of the source trajectory: env.reset(seed=seed, options=...) (see reset_task) + the recorded actions re-simulate it",
    EXPERT_INDEX: f"acting expert: {dict(enumerate(EXPERTS))}",
    SEGMENT_INDEX: "index of the expert segment within its trajectory",
    SEGMENT_OUTCOME: f"segment outcome: {dict(enumerate(SEGMENT_OUTCOMES))}",
    RECOVERY: "the step is a recovery motion of the planner (backing off before a retry)",
    ATTEMPT: "recovery motions completed earlier in the same segment",
    FSM_STATE: f"planner state that produced the action: {dict(enumerate(FSM_STATES))}",
    TRAJECTORY_SUCCESS: "the source trajectory ended in task success",
    RESET_TASK: f"how the source trajectory began: {dict(enumerate(RESET_TASKS))}, the env reset "
    "options={'task': <name>} (full: at the dock; nav: anywhere in the aisles, any heading); the whole task follows either way",
    FULL_INDEX: "global index of the same step in the full dataset",
    FULL_FRAME_INDEX: "frame_index of the same step in its full episode",
    IMAGE_RENDERED: "the fork camera was rendered for this observation (the planner asks for it only while picking)",
    PRIV_BASE_POSE: "ground-truth vehicle pose (never an expert input)",
    PRIV_CARGO_POSE: "ground-truth pallet pose (never an expert input)",
}

WHAT = {
    "nav": "Navigation-expert demonstrations. One episode per navigation segment (to the pick zone, or to the "
    "slot while carrying); the record: LiDAR scan, the moving-obstacle scan, the planner's path ahead and goal, the "
    "map's clearance, the goal in the body frame, ego state, the previous step's manoeuvre; beside the action, the "
    "manoeuvre the demonstrator chose.",
    "pick": "Picking-expert demonstrations. One episode per picking segment; the record: the 84x84 fork-camera image, "
    "the perceived pallet relative to the seated pose, ego state, the previous step's manoeuvre; beside the action, "
    "the manoeuvre the demonstrator chose.",
    "place": "Placing-expert demonstrations. One episode per placing segment; the record: the perceived pose error of "
    "the load to the slot (raw and filtered), ego state, distance backed out since the release.",
    "full": "Whole task trajectories, one episode per trajectory: every step with all low-dimensional observations, "
    "the action, all three experts' rewards, the acting expert and ground-truth poses for replay. A trajectory begins "
    "at the dock or, for the share of seeds hmer-collect --nav-starts picks, anywhere in the aisles at any heading "
    "(the reset_task column).",
    "full_images": "Whole task trajectories with camera images added by re-simulation from seed and recorded actions.",
}


def _names_doc(key: str, names: list[str] | None) -> str:
    if not names or key in (OBS_LIDAR, OBS_IMAGE_FRONT, OBS_ENV_STATE):
        return ""
    units = NAME_UNITS.get(key, {})
    parts = []
    for i, n in enumerate(names):
        u = units.get(n, "")
        parts.append(f"{i}: `{n}`" + (f" ({u})" if u else ""))
    return "; ".join(parts)


def feature_table(features: dict[str, dict[str, Any]]) -> str:
    rows = ["| key | dtype | shape | meaning | named indices (units) |", "| --- | --- | --- | --- | --- |"]
    for key, ft in features.items():
        if key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
            continue
        doc = FEATURE_DOCS.get(key, "")
        if key == OBS_STATE and ft.get("names") and len(ft["names"]) != len(STATE_NAMES):
            doc = "ego entries the pick expert sees"
        rows.append(f"| `{key}` | {ft['dtype']} | {tuple(ft['shape'])} | {doc} | {_names_doc(key, ft.get('names'))} |")
    packed = packed_keys(features)
    if packed:
        full = with_packed_features(features)
        rows += [
            "",
            "`observation.environment_state` holds these record fields, each once, in this order (its `names` are "
            "`<field>.<name>`; `hmer_data.dataset_io.unpack_record_fields` cuts them apart):",
            "",
            "| field | dtype | shape | meaning | named indices (units) |",
            "| --- | --- | --- | --- | --- |",
        ]
        for key in packed:
            ft = full[key]
            rows.append(f"| `{key}` | {ft['dtype']} | {tuple(ft['shape'])} | {FEATURE_DOCS.get(key, '')} | {_names_doc(key, ft.get('names'))} |")
    return "\n".join(rows)


def card_body(name: str, repo_id: str, features: dict[str, dict[str, Any]], prov: dict[str, Any]) -> str:
    s = prov.get("summary", {})
    cfg = prov.get("config", {})
    rate = s.get("success_rate")
    reasons = ", ".join(f"{k}: {v}" for k, v in sorted(s.get("failure_reasons", {}).items())) or "none"
    folder = name
    # Without video nothing is decoded: naming pyav skips LeRobot's noisy torchcodec probe (README).
    backend = "" if any(ft["dtype"] == "video" for ft in features.values()) else ', video_backend="pyav"'
    lines = [
        f"**{repo_id}** ({name}). " + WHAT.get(name, ""),
        "",
        "Part of one `hmer-collect` run: the sibling datasets `nav`, `pick`, `place` and `full` come from the same "
        "trajectories. Every frame of `full` is in exactly one phase dataset (`full_index` links them).",
        "",
        "A phase dataset's `observation.*` features are its expert's *record*: the sensors plus what the observation "
        "pipeline (`hmer_data.planner.pipeline`) perceives and remembers, computed the same way whichever controller "
        "acts. The demonstrator is a function of the record alone: on every frame that is not a recovery motion, "
        "`hmer_data.planner.demonstrator_decision(expert, observation)` returns the recorded `action` and (nav, pick) "
        "the recorded `manoeuvre`, so a learner can imitate both and the demonstrator can label any state a learner "
        "reaches. No observation holds the current step's manoeuvre: the record carries only the previous one.",
        "",
        "## How it was made",
        "",
        f"- Demonstrator: `{cfg.get('planner_method', '?')}` (rule-based skills: A* path tracking, visual servoing on the "
        "pallet, a pose-error controller; under the Semantic Task Planner unless sequential), in "
        f"`{prov.get('env_id')}` (env version {prov.get('env_version')}, model hash `{prov.get('model_hash')}`), "
        f"MuJoCo timestep {prov.get('physics_timestep_s')} s, control at {FPS} Hz (fps = {FPS}).",
        f"- Seeds: collection seeds [{s.get('seed_range', ['?', '?'])[0]}, {s.get('seed_range', ['?', '?'])[1]}) in order; "
        f"{s.get('seeds_used')} trajectories run, {s.get('successes')} succeeded, {s.get('failures')} failed "
        f"(success rate {rate:.1%}; failure reasons: {reasons})."
        if rate is not None
        else "- Seeds: see meta/hmer_provenance.json.",
        f"- Kept: the first {cfg.get('trajectories')} successful trajectories in seed order"
        + (
            f", plus the {s.get('failures_kept')} failed ones among those seeds (trajectory_success = false)"
            if cfg.get("keep_failures")
            else ""
        )
        + f"; {s.get('trajectories_kept')} trajectories.",
        f"- Code: hmer-data commit `{prov.get('git_commit')}`; packages: "
        + ", ".join(f"{k} {v}" for k, v in (prov.get("packages") or {}).items() if v)
        + ".",
        f"- Full record (resolved config, seed lists, failures, shards): [meta/{PROVENANCE_FILE}](meta/{PROVENANCE_FILE}).",
        "",
        "## Features",
        "",
        f"Task string: `{TASK_STRINGS.get(name if name in TASK_STRINGS else 'full')}`.",
        "",
        feature_table(features),
        "",
        "Segment outcomes: `completed` = the expert's job was done (the planner moved on, or the task succeeded); "
        "`recovery` = the segment ended in a recovery motion (the expert failed and the planner backed off); "
        "`failed` = the trajectory ended without success during the segment. For behavioural cloning, a common "
        "filter is `recovery == False` (the backing-off motions are the planner's, not the expert's).",
        "",
        "## Loading",
        "",
        "```python",
        "from lerobot.datasets.lerobot_dataset import LeRobotDataset",
        "",
        f'ds = LeRobotDataset("{repo_id}", root="path/to/{folder}"{backend})  # no network needed',
        "frame = ds[0]",
        "```",
        "",
        "Named indices come from `hmer_data.keys` (e.g. `STATE_NAMES`); `ds.meta.features[key]['names']` lists them too."
        + (
            ""
            if backend == ""
            else " The dataset holds no video: `video_backend=\"pyav\"` only skips LeRobot's probe for torchcodec, which logs "
            "its whole loading traceback where FFmpeg's libraries are missing."
        ),
    ]
    return "\n".join(lines)


def data_figures(root: Path, name: str) -> str:
    """A "Contents" section computed from the dataset's own columns: sizes, starts, recoveries, manoeuvre classes."""
    import numpy as np

    from hmer_data.dataset_io import read_columns
    from hmer_data.keys import MANOEUVRE, NO_MANOEUVRE

    info = read_info(root)
    feats = info["features"]
    keys = [k for k in (TRAJECTORY_INDEX, RECOVERY, RESET_TASK, MANOEUVRE) if k in feats]
    cols = read_columns(root, keys)
    n = int(info["total_frames"])
    files = sorted((Path(root)).rglob("*"))
    size = sum(f.stat().st_size for f in files if f.is_file() and f.name != "README.md")
    out = [
        "## Contents",
        "",
        f"Computed from the data: {info['total_episodes']:,} episodes, {n:,} frames ({n / FPS / 3600:.2f} h at {FPS} Hz), "
        f"from {len(np.unique(cols[TRAJECTORY_INDEX])) if n else 0:,} trajectories; {size / 2**20:,.1f} MiB on disk.",
    ]
    if RECOVERY in cols and n:
        out.append(f"Recovery frames (the planner's back-offs): {int(cols[RECOVERY].sum()):,} ({cols[RECOVERY].mean():.2%}).")
    if RESET_TASK in cols and n:
        traj, first = np.unique(cols[TRAJECTORY_INDEX], return_index=True)
        starts = np.bincount(cols[RESET_TASK][first].astype(int), minlength=len(RESET_TASKS))
        out.append("Trajectories by start (`reset_task`): " + ", ".join(f"{RESET_TASKS[i]} {int(c):,}" for i, c in enumerate(starts) if c) + ".")
    if MANOEUVRE in cols and n:
        names = feats[MANOEUVRE]["names"]
        m = cols[MANOEUVRE].astype(int).reshape(-1)
        counts = np.bincount(m[m >= 0], minlength=len(names))
        none = int((m < 0).sum())  # NO_MANOEUVRE: the planner's recovery motions, which no expert decided
        out += [
            "",
            "The `manoeuvre` column is the demonstrator's discrete decision at each frame (a class index; "
            "`meta/info.json` names the classes): what a learned expert must choose itself, beside the continuous action. "
            "Frames per class:",
            "",
            "| class | name | frames | share |",
            "| --- | --- | --- | --- |",
            *(f"| {i} | `{nm}` | {int(c):,} | {c / n:.1%} |" for i, (nm, c) in enumerate(zip(names, counts, strict=False))),
            *([f"| {NO_MANOEUVRE} | none (the planner's recovery motion) | {none:,} | {none / n:.1%} |"] if none else []),
        ]
    return "\n".join(out)


def card_kwargs(root: Path, name: str, repo_id: str, prov: dict[str, Any]) -> dict[str, str]:
    """The card fields of a dataset, as ``LeRobotDataset.push_to_hub(**card_kwargs)`` takes them."""
    from lerobot.datasets.io_utils import load_info

    info = load_info(root)  # meta/info.json only (loading the whole metadata costs seconds)
    body = card_body(name, repo_id, info.features, prov) + "\n\n" + data_figures(root, name)
    return {"dataset_description": body, "paper": PAPER, "citation_bibtex": CITATION_BIBTEX}


def card_tags(name: str) -> list[str]:
    return ["hmer", "forklift", "mujoco", name]


def hub_card(root: Path, name: str, repo_id: str, prov: dict[str, Any], license: str = LICENSE):
    """The dataset card (a ``huggingface_hub.DatasetCard``) that README.md holds, built as a push builds it."""
    from lerobot.datasets.io_utils import load_info
    from lerobot.datasets.utils import create_lerobot_dataset_card

    return create_lerobot_dataset_card(
        tags=card_tags(name), dataset_info=load_info(root), license=license, repo_id=repo_id, **card_kwargs(root, name, repo_id, prov)
    )


def write_docs(root: Path, name: str, repo_id: str, prov: dict[str, Any]) -> None:
    """Write meta/hmer_provenance.json and a README.md dataset card into a finished dataset."""
    (root / "meta" / PROVENANCE_FILE).write_text(json.dumps(prov, indent=1, default=str))
    hub_card(root, name, repo_id, prov).save(str(root / "README.md"))


def write_dataset_docs(cfg, summary: dict[str, Any], merged: Path) -> None:
    """Provenance and card for each merged dataset of a collection run."""
    from hmer_data.provenance import provenance

    for name in DATASETS:
        root = merged / name
        if not root.exists():
            continue
        prov = provenance(
            {"dataset": name, "tool": "hmer-collect", "config": cfg.resolved(), "fingerprint": cfg.fingerprint(), "summary": summary}
        )
        write_docs(root, name, f"{cfg.repo_prefix}_{name}", prov)


def read_provenance(root: Path) -> dict[str, Any]:
    return json.loads((root / "meta" / PROVENANCE_FILE).read_text())
