"""LeRobot's own tools on our datasets and env: lerobot-train on the phase datasets, lerobot-eval --env.type=hmer."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from hmer_data.keys import OBS_ENV_STATE, OBS_IMAGE_FRONT, OBS_PREV_MANOEUVRE, OBS_STATE, Expert
from hmer_data.records import ENV_STATE_KEYS, RECORD_KEYS

BIN = Path(sys.executable).parent
# One torch thread, no network: what the README's offline commands set.
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "MUJOCO_GL": "egl"}
PROBE = "'torchcodec' is installed but cannot be loaded"


def _columns(root: Path, keys) -> dict[str, np.ndarray]:
    from hmer_data.dataset_io import read_columns

    cols = read_columns(root, list(keys))
    return {k: np.asarray(v, dtype=np.float32).reshape(len(v), -1) for k, v in cols.items()}


# -- the export: what ACT and Diffusion read holds what the expert sees -------------------------------
@pytest.mark.parametrize("expert", ["nav", "pick", "place"])
def test_environment_state_is_the_rest_of_the_record(bc_run, expert):
    """The record's other fields are stored once, inside the environment state, in ENV_STATE_KEYS' order."""
    from hmer_data.collect.features import record_feature
    from hmer_data.dataset_io import read_record_table

    info = json.loads((bc_run / expert / "meta" / "info.json").read_text())
    feature = info["features"][OBS_ENV_STATE]
    parts = ENV_STATE_KEYS[Expert(expert)]
    assert not set(parts) & set(info["features"])  # no part in a column of its own as well
    names = [f"{k.removeprefix('observation.')}.{n}" for k in parts for n in record_feature(expert, k)["names"]]
    assert feature["names"] == names and feature["shape"][0] == len(names)
    files = sorted((bc_run / expert / "data").glob("*/*.parquet"))
    table = read_record_table(files, [OBS_ENV_STATE, *parts], info["features"])
    cols = {k: np.asarray(table[k].to_pylist(), np.float32).reshape(table.num_rows, -1) for k in [OBS_ENV_STATE, *parts]}
    np.testing.assert_array_equal(cols[OBS_ENV_STATE], np.concatenate([cols[k] for k in parts], axis=1))
    assert [cols[k].shape[1] for k in parts] == [int(np.prod(RECORD_KEYS[Expert(expert)][k])) for k in parts]


@pytest.mark.parametrize("policy_type", ["act", "diffusion"])
@pytest.mark.parametrize("expert", ["nav", "pick", "place"])
def test_lerobot_policies_read_every_input_of_the_expert(bc_run, expert, policy_type):
    """The inputs ACT and Diffusion actually use (state, images, environment state) cover the expert's whole
    record but the previous manoeuvre: a controller's own output fed back, which a LeRobot policy never
    predicts (in our LeRobot env it would stay at its reset value)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy_config
    from lerobot.utils.feature_utils import dataset_to_policy_features

    meta = LeRobotDatasetMetadata(f"local/bc_run_{expert}", root=bc_run / expert)
    features = dataset_to_policy_features(meta.features)
    cfg = make_policy_config(policy_type, device="cpu")
    cfg.input_features = {k: f for k, f in features.items() if k.startswith("observation.")}
    used = {OBS_STATE} if cfg.robot_state_feature else set()
    used |= set(cfg.image_features)
    if cfg.env_state_feature is not None:
        used |= set(ENV_STATE_KEYS[Expert(expert)])
        assert cfg.env_state_feature.shape[0] == sum(int(np.prod(s)) for k, s in RECORD_KEYS[Expert(expert)].items() if k in ENV_STATE_KEYS[Expert(expert)])
    assert used == set(RECORD_KEYS[Expert(expert)]) - {OBS_PREV_MANOEUVRE}


def test_env_state_copy_of_an_older_dataset_equals_the_export(bc_run, tmp_path):
    """hmer-collect env-state on a dataset of the older layout (each record field in its own column, no
    environment state) gives back the column the collector writes."""
    from lerobot.datasets.dataset_tools import add_features, remove_feature
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from hmer_data.collect.features import record_feature
    from hmer_data.dataset_io import read_record_table

    info = json.loads((bc_run / "place" / "meta" / "info.json").read_text())
    parts = ENV_STATE_KEYS[Expert.PLACE]
    table = read_record_table(sorted((bc_run / "place" / "data").glob("*/*.parquet")), list(parts), info["features"])
    fields = {k: (np.asarray(table[k].to_pylist(), np.float32), record_feature("place", k)) for k in parts}
    split = tmp_path / "split"
    add_features(LeRobotDataset("local/bc_run_place", root=bc_run / "place"), fields, output_dir=split / "place", repo_id="local/split_place")
    old = tmp_path / "old"
    remove_feature(LeRobotDataset("local/split_place", root=split / "place"), OBS_ENV_STATE, output_dir=old / "place", repo_id="local/old_place")
    out = subprocess.run([BIN / "hmer-collect", "env-state", "--run", old, "--out", tmp_path / "new", "--datasets", "place"], env=ENV, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    new = tmp_path / "new" / "place"
    np.testing.assert_array_equal(_columns(new, [OBS_ENV_STATE])[OBS_ENV_STATE], _columns(bc_run / "place", [OBS_ENV_STATE])[OBS_ENV_STATE])
    stats = json.loads((new / "meta" / "stats.json").read_text())[OBS_ENV_STATE]
    ref = json.loads((bc_run / "place" / "meta" / "stats.json").read_text())[OBS_ENV_STATE]
    np.testing.assert_allclose(stats["mean"], ref["mean"], rtol=1e-5, atol=1e-6)
    again = subprocess.run([BIN / "hmer-collect", "env-state", "--run", tmp_path / "new", "--out", tmp_path / "x"], env=ENV, capture_output=True, text=True)
    assert again.returncode == 2 and again.stderr.count("\n") == 1, again.stderr


# -- the env as LeRobot's rollout sees it ------------------------------------------------------------
def test_hmer_is_found_by_lerobots_plugin_discovery():
    """A fresh interpreter knows --env.type=hmer after LeRobot's own plugin discovery, and only then."""
    code = (
        "from lerobot.envs.configs import EnvConfig\n"
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "before = 'hmer' in EnvConfig.get_known_choices()\n"
        "register_third_party_plugins()\n"
        "cfg = EnvConfig.get_choice_class('hmer')(task='place')\n"
        "print(before, sorted(set(cfg.features_map.values())), cfg.features_map['agent_pos'])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    before, rest = out.stdout.strip().split(" ", 1)
    assert before == "False"
    assert rest == f"{sorted({*RECORD_KEYS[Expert.PLACE], OBS_ENV_STATE, 'action'})} {OBS_STATE}"


def test_env_config_refuses_an_unknown_task():
    from hmer_data.lerobot.config import HmerEnv

    with pytest.raises(ValueError, match="--env.task must be one of nav, pick, place, full"):
        HmerEnv(task="transport")


def test_env_starts_from_our_subtask_resets_on_evaluation_seeds():
    from hmer_data.envs.forklift_env import ForkliftWarehouseEnv
    from hmer_data.lerobot.env import HmerLeRobotEnv
    from hmer_data.seeds import evaluation_seeds

    env = HmerLeRobotEnv("place", split="evaluation")
    obs, info = env.reset(seed=3)
    ours = ForkliftWarehouseEnv()
    _, ref_info = ours.reset(seed=evaluation_seeds(4)[3], options={"task": "place"})
    assert info["scenario_seed"] == evaluation_seeds(4)[3]
    assert env.base.scenario.to_dict() == ours.scenario.to_dict()
    np.testing.assert_array_equal(env.base_info["privileged"]["base_pose"], ref_info["privileged"]["base_pose"])
    assert env.observation_space.contains(obs)
    env.close()
    ours.close()


def test_env_defaults_to_tuning_scenarios_so_training_time_evaluation_never_sees_evaluation_ones():
    """lerobot-train evaluates in the env built from --env (HmerEnv's defaults): tuning scenarios, within their range."""
    from hmer_data.lerobot.config import HmerEnv
    from hmer_data.lerobot.env import HmerLeRobotEnv
    from hmer_data.seeds import EVALUATION, TUNING, tuning_seeds

    assert HmerEnv(task="place").gym_kwargs["split"] == "tuning"
    env = HmerLeRobotEnv("place")
    _, info = env.reset(seed=3)
    assert info["scenario_seed"] == tuning_seeds(4)[3] and info["scenario_seed"] not in EVALUATION
    with pytest.raises(ValueError, match=f"tuning seed range \\[{TUNING.start}, {TUNING.stop}\\)"):
        env.reset(seed=len(TUNING))
    env.close()


class DemonstratorPolicy(torch.nn.Module):
    """Our rule-based demonstrator acting on what LeRobot's rollout hands a policy (its batch of inputs)."""

    def __init__(self, expert: str):
        super().__init__()
        self.expert = expert

    def reset(self) -> None:
        pass

    def select_action(self, batch: dict) -> torch.Tensor:
        from hmer_data.planner.demonstrator import demonstrator_action

        actions = []
        for i in range(len(batch[OBS_STATE])):
            rec = {}
            for k in RECORD_KEYS[Expert(self.expert)]:
                v = batch[k][i]
                rec[k] = (v.permute(1, 2, 0) * 255).round().to(torch.uint8).numpy() if k == OBS_IMAGE_FRONT else v.numpy()
            actions.append(torch.from_numpy(demonstrator_action(self.expert, rec)))
        return torch.stack(actions)


@pytest.mark.parametrize("task", ["nav", "pick", "place"])
def test_lerobot_rollout_success_agrees_with_our_subtask_evaluation(task):
    """LeRobot's own rollout of our demonstrator in --env.type=hmer succeeds exactly where our sub-task evaluation says it does."""
    from lerobot.scripts.lerobot_eval import rollout

    from hmer_data.eval.subtasks import run
    from hmer_data.lerobot.config import HmerEnv
    from hmer_data.seeds import evaluation_seeds

    envs = HmerEnv(task=task, split="evaluation").create_envs(n_envs=2)
    vec = next(iter(next(iter(envs.values())).values()))
    same = lambda x: x  # noqa: E731  (no pre- or post-processing: the demonstrator reads our raw keys)
    out = rollout(vec, DemonstratorPolicy(task), same, same, same, same, seeds=[0, 1])
    vec.close()
    lerobot_success = out["success"].any(dim=1).tolist()
    ours = [r["success"] for r in run("rule-based", evaluation_seeds(2), None, 1, (task,))]
    assert lerobot_success == ours
    assert any(ours), "the demonstrator should succeed on one of the first two evaluation scenarios"


def test_is_success_is_false_until_the_subtask_is_done():
    from hmer_data.lerobot.env import HmerLeRobotEnv

    env = HmerLeRobotEnv("pick", episode_length=5)
    env.reset(seed=0)
    infos = [env.step(np.zeros(4, np.float32)) for _ in range(5)]
    assert [i[4]["is_success"] for i in infos] == [False] * 5
    assert [i[3] for i in infos] == [False] * 4 + [True]  # truncated at the episode length
    env.close()


# -- lerobot-train and lerobot-eval themselves ----------------------------------------------------------
def _train(dataset: Path, policy: str, out: Path, steps: int = 2, extra: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    args = [
        BIN / "lerobot-train",
        f"--policy.type={policy}",
        f"--dataset.repo_id=local/{dataset.parent.name}_{dataset.name}",
        f"--dataset.root={dataset}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        f"--output_dir={out}",
        f"--steps={steps}",
        "--batch_size=2",
        "--num_workers=0",
        "--wandb.enable=false",
        f"--save_freq={steps}",
        "--log_freq=1",
        "--policy.pretrained_backbone_weights=null",  # offline: no ImageNet weights to download
        *extra,
    ]
    if policy == "act":
        args += ["--policy.chunk_size=10", "--policy.n_action_steps=5", "--policy.dim_model=64", "--policy.dim_feedforward=128"]
    else:
        args += ["--policy.horizon=8", "--policy.n_action_steps=4", "--policy.num_inference_steps=2", "--policy.down_dims=[32,64]", "--policy.use_group_norm=true"]
    return subprocess.run(args, env=ENV, capture_output=True, text=True)


def _check_trained(run: subprocess.CompletedProcess, out: Path, expert: str) -> Path:
    assert run.returncode == 0, run.stderr[-3000:]
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "model.safetensors").is_file()
    inputs = json.loads((ckpt / "config.json").read_text())["input_features"]
    # the dataset's record: its own columns, and the rest once inside the environment state
    assert set(inputs) >= {*(k for k in RECORD_KEYS[Expert(expert)] if k not in ENV_STATE_KEYS[Expert(expert)]), OBS_ENV_STATE}
    assert PROBE not in run.stdout + run.stderr
    return ckpt


@pytest.fixture(scope="module")
def tiny_act_place(bc_run, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("act") / "place"
    return _check_trained(_train(bc_run / "place", "act", out), out, "place")


def test_lerobot_train_act_on_place(tiny_act_place):
    assert tiny_act_place.is_dir()


def test_lerobot_eval_of_act_in_hmer_writes_the_episodes_success(tiny_act_place, tmp_path):
    out = tmp_path / "eval"
    run = subprocess.run(
        [
            BIN / "lerobot-eval",
            f"--policy.path={tiny_act_place}",
            "--env.type=hmer",
            "--env.task=place",
            "--env.episode_length=40",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            "--eval.use_async_envs=false",
            "--seed=0",
            "--policy.device=cpu",
            f"--output_dir={out}",
        ],
        env=ENV,
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    report = json.loads((out / "eval_info.json").read_text())
    successes = report["per_task"][0]["metrics"]["successes"]
    assert len(successes) == 2 and all(isinstance(s, bool) for s in successes)
    assert report["overall"]["n_episodes"] == 2
    assert report["overall"]["pc_success"] == pytest.approx(100.0 * sum(successes) / 2)
    assert PROBE not in run.stdout + run.stderr


def test_lerobot_train_act_on_pick_with_images(bc_run, tmp_path):
    out = tmp_path / "pick"
    ckpt = _check_trained(_train(bc_run / "pick", "act", out), out, "pick")
    assert OBS_IMAGE_FRONT in json.loads((ckpt / "config.json").read_text())["input_features"]


@pytest.mark.slow
@pytest.mark.parametrize("expert", ["pick", "place"])
def test_lerobot_train_diffusion(bc_run, tmp_path, expert):
    out = tmp_path / expert
    _check_trained(_train(bc_run / expert, "diffusion", out), out, expert)
