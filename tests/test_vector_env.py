"""``SharedMemoryVectorEnv``: the batches of gymnasium's ``SyncVectorEnv``, and errors, not hangs."""

from __future__ import annotations

import functools
import multiprocessing
import os
import signal
import time

import gymnasium as gym
import numpy as np
import pytest

from hmer_data.envs import ENV_ID, EnvConfig
from hmer_data.envs.vector import SharedMemoryVectorEnv

EPISODE_STEPS = 25
"""Short episodes, so that a 60-step rollout truncates and autoresets every env twice."""


def short_env(**overrides) -> gym.Env:
    """A module-level factory (it has to pickle into the spawned workers)."""
    return gym.make(ENV_ID, config=EnvConfig(max_episode_steps=EPISODE_STEPS, **overrides))


class FailsAtStep(gym.Wrapper):
    """Raises on its ``n``-th step."""

    def __init__(self, env: gym.Env, n: int):
        super().__init__(env)
        self.n, self.count = n, 0

    def step(self, action):
        self.count += 1
        if self.count == self.n:
            raise ValueError(f"step {self.n} fails on purpose")
        return self.env.step(action)


def failing_env(n: int) -> gym.Env:
    return FailsAtStep(short_env(), n)


class FailsAtReset(gym.Wrapper):
    """Raises on its ``n``-th reset."""

    def __init__(self, env: gym.Env, n: int):
        super().__init__(env)
        self.n, self.count = n, 0

    def reset(self, **kwargs):
        self.count += 1
        if self.count == self.n:
            raise ValueError(f"reset {self.n} fails on purpose")
        return self.env.reset(**kwargs)


def failing_reset_env(n: int) -> gym.Env:
    return FailsAtReset(short_env(), n)


class SlowInWorkers(gym.Wrapper):
    """``slow(x)`` returns ``x``; in a worker process only after a pause."""

    def slow(self, x):
        if multiprocessing.current_process().name != "MainProcess":
            time.sleep(0.5)
        return x


def slow_env() -> gym.Env:
    return SlowInWorkers(short_env())


def broken_env() -> gym.Env:
    raise OSError("this factory cannot build its env")


def exiting_env() -> gym.Env:
    os._exit(3)  # dies without a word, as a worker whose imports fail does


def rollout(envs: gym.vector.VectorEnv, steps: int, seed: int) -> list:
    """reset + ``steps`` steps of fixed pseudo-random actions; every return value, in order."""
    rng = np.random.default_rng(seed)
    out = [envs.reset(seed=seed)]
    for _ in range(steps):
        a = rng.uniform(-1.0, 1.0, (envs.num_envs, 4)).astype(np.float32)
        a[:, 0] *= 0.3  # stay clear of the racks for most of an episode
        out.append(envs.step(a))
    return out


@pytest.mark.parametrize(
    ("spin_s", "info_bytes"),
    [(None, 1 << 16), (0.0, 16)],
    ids=["spin-then-block, info in shared memory", "block at once, info over the pipe"],
)
def test_same_batches_as_sync_vector_env(spin_s, info_bytes):
    fns = [short_env] * 2
    sync = gym.vector.SyncVectorEnv(fns)
    shm = SharedMemoryVectorEnv(fns, spin_s=spin_s, info_bytes=info_bytes)
    try:
        assert shm.observation_space == sync.observation_space
        assert shm.action_space == sync.action_space
        expected, got = rollout(sync, 60, seed=3), rollout(shm, 60, seed=3)
    finally:
        sync.close()
        shm.close()
    truncations = np.sum([r[3] for r in expected[1:]], axis=0)
    assert (truncations >= 2).all(), "the rollout must cross autoresets in every env"
    for t, (e, g) in enumerate(zip(expected, got, strict=True)):
        np.testing.assert_equal(g, e, err_msg=f"return {t} differs")


def test_camera_frames_match_sync_vector_env():
    fns = [functools.partial(short_env, camera=True, camera_always=True)] * 2
    sync, shm = gym.vector.SyncVectorEnv(fns), SharedMemoryVectorEnv(fns)
    try:
        expected, got = rollout(sync, 5, seed=11), rollout(shm, 5, seed=11)
    finally:
        sync.close()
        shm.close()
    key = "observation.images.front"
    assert expected[-1][0][key].any(), "frames must not be blank"
    for e, g in zip(expected, got, strict=True):
        np.testing.assert_array_equal(g[0][key], e[0][key])


def test_reset_mask_and_attributes():
    envs = SharedMemoryVectorEnv([short_env] * 2)
    try:
        obs, _ = envs.reset(seed=0)
        envs.step(np.zeros((2, 4), np.float32))
        before = envs.step(np.zeros((2, 4), np.float32))[0]
        after, info = envs.reset(seed=[None, 7], options={"reset_mask": np.array([False, True])})
        for k in obs:
            np.testing.assert_array_equal(after[k][0], before[k][0])  # env 0 untouched
        assert list(info["_stage"]) == [False, True]
        assert envs.get_attr("spec")[1].id == ENV_ID
        envs.set_attr("tag", [10, 20])
        assert envs.get_attr("tag") == (10, 20)
        with pytest.raises(RuntimeError, match="sub-environment 1 raised during get_attr.*does not pickle"):
            envs.get_attr("get_handover_state")  # read, not called: a bound method of an env in another process
        assert envs.get_attr("tag") == (10, 20)  # the worker survives a result that does not pickle
        states = envs.call("get_handover_state")
        assert len(states) == 2 and not np.array_equal(states[0]["physics"], states[1]["physics"])
    finally:
        envs.close()
    with pytest.raises(RuntimeError, match="closed"):
        envs.step(np.zeros((2, 4), np.float32))


def test_a_failing_step_names_its_sub_environment():
    envs = SharedMemoryVectorEnv([short_env, functools.partial(failing_env, 3)])
    try:
        envs.reset(seed=0)
        envs.step(np.zeros((2, 4), np.float32))
        envs.step(np.zeros((2, 4), np.float32))
        with pytest.raises(RuntimeError, match=r"sub-environment 1 raised during step: ValueError.*on purpose"):
            envs.step(np.zeros((2, 4), np.float32))
        envs.step(np.zeros((2, 4), np.float32))  # the worker survives its env's exception
    finally:
        envs.close()


@pytest.mark.parametrize("info_bytes", [1 << 16, 16], ids=["info in shared memory", "info over the pipe"])
def test_a_failing_step_in_the_caller_leaves_no_reply_behind(info_bytes):
    """Sub-environment 0 steps in the caller: when it raises, the workers' replies are still collected."""
    envs = SharedMemoryVectorEnv([functools.partial(failing_env, 3), short_env], info_bytes=info_bytes)
    zeros = np.zeros((2, 4), np.float32)
    try:
        envs.reset(seed=0)
        envs.step(zeros)
        t2 = envs.step(zeros)[4]["cycle_time_s"][1]
        with pytest.raises(ValueError, match="on purpose"):
            envs.step(zeros)  # sub-environment 1 still takes its third step
        t4 = envs.step(zeros)[4]["cycle_time_s"][1]
        # a reply left in the pipe would make every later step return the previous step's info
        assert t4 - t2 == pytest.approx(2 / EnvConfig().control_hz)
    finally:
        envs.close()


def test_a_failing_call_or_reset_in_the_caller_leaves_no_reply_behind():
    """The same for the commands that answer over the pipe: no answer may come one command late."""
    envs = SharedMemoryVectorEnv([functools.partial(failing_reset_env, 2), short_env])
    sync = gym.vector.SyncVectorEnv([short_env] * 2)
    try:
        envs.reset(seed=0)
        with pytest.raises(AttributeError):
            envs.call("no_such_attribute")  # every env raises; env 0, in this process, first
        envs.set_attr("tag", [1, 2])
        assert envs.get_attr("tag") == (1, 2)
        with pytest.raises(ValueError, match="reset 2 fails on purpose"):
            envs.reset(seed=1)  # sub-environment 1 still resets
        obs, _ = envs.reset(seed=3)
        want, _ = sync.reset(seed=3)
        for k in want:
            assert np.array_equal(obs[k], want[k]), k
    finally:
        envs.close()
        sync.close()


def test_an_interrupted_wait_leaves_no_answer_for_the_next_command():
    """Ctrl-C while the caller waits for a worker: the late reply is not taken for the next one."""

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    envs = SharedMemoryVectorEnv([slow_env] * 2)
    old = signal.signal(signal.SIGALRM, interrupt)
    try:
        envs.reset(seed=0)
        signal.setitimer(signal.ITIMER_REAL, 0.1)
        with pytest.raises(KeyboardInterrupt):
            envs.call("slow", "late")  # the worker answers 0.4 s after the interrupt
        envs.set_attr("tag", [1, 2])
        assert envs.get_attr("tag") == (1, 2)
        assert envs.call("slow", "now") == ("now", "now")
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
        envs.close()


INTERRUPTED_REQUESTS = """
import functools
from multiprocessing.connection import Connection

import gymnasium as gym
import numpy as np

from hmer_data.envs import ENV_ID, EnvConfig
from hmer_data.envs.vector import SharedMemoryVectorEnv

real_send, cut = Connection.send, {}


def send(self, obj):  # a Ctrl-C just before, or just after, a request's arguments go out
    if cut.pop("before", False):
        raise KeyboardInterrupt
    real_send(self, obj)
    if cut.pop("after", False):
        raise KeyboardInterrupt


if __name__ == "__main__":
    Connection.send = send
    make = functools.partial(gym.make, ENV_ID, config=EnvConfig(max_episode_steps=25))
    envs = SharedMemoryVectorEnv([make] * 2)
    sync = gym.vector.SyncVectorEnv([make] * 2)
    envs.reset(seed=0)
    interrupted = 0
    for where, value in (("after", 7), ("before", 8)):
        cut[where] = True
        try:
            envs.set_attr("tag", [value, value])
        except KeyboardInterrupt:
            interrupted += 1
        envs.set_attr("tag", [1, 2])
        assert envs.get_attr("tag") == (1, 2), (where, envs.get_attr("tag"))
        cut[where] = True
        try:
            envs.reset(seed=5)
        except KeyboardInterrupt:
            interrupted += 1
        obs, _ = envs.reset(seed=3)
        want, _ = sync.reset(seed=3)
        assert all(np.array_equal(obs[k], want[k]) for k in want), where
    envs.close()
    print("ok" if interrupted == 4 else f"only {interrupted} of 4 requests were cut short")
"""


def test_a_request_cut_short_by_ctrl_c_is_skipped(tmp_path):
    """A Ctrl-C inside a request, before or after its arguments are sent: later requests get their own answers."""
    import subprocess
    import sys

    script = tmp_path / "interrupted_requests.py"
    script.write_text(INTERRUPTED_REQUESTS)
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-2000:]


def test_a_dead_worker_raises_instead_of_hanging():
    envs = SharedMemoryVectorEnv([short_env] * 2)
    try:
        envs.reset(seed=0)
        os.kill(envs.worker_pids[0], signal.SIGKILL)
        with pytest.raises(RuntimeError, match="sub-environment 1's worker exited"):
            for _ in range(100):
                envs.step(np.zeros((2, 4), np.float32))
    finally:
        envs.close()


def test_a_factory_that_fails_is_reported():
    with pytest.raises(RuntimeError, match="sub-environment 1 failed to build"):
        SharedMemoryVectorEnv([short_env, broken_env])


def test_a_worker_that_dies_while_building_is_reported():
    with pytest.raises(RuntimeError, match=r"sub-environment 1's worker exited \(exit code 3\) before building"):
        SharedMemoryVectorEnv([short_env, exiting_env])
