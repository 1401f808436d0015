"""The training pipeline end to end on small synthetic episodes: samples, loss decrease,
checkpoint and resume, and the ``adaptor collect`` / ``adaptor train`` commands."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from controller.cli import main
from drivers.episode import Episode
from policies.dataset import DatasetConfig, IntentDataset
from policies.episodes import write_episode, episode_path
from policies.intent_tokens import IntentTokenConfig
from policies.model import AdaptorConfig
from policies.train import TrainConfig, load_policy_files, train

T = 60
TINY = AdaptorConfig(d_model=32, n_heads=2, intention_layers=1, action_layers=1)


def _episodes(n: int = 3) -> list[Episode]:
    out = []
    for k in range(n):
        t = np.linspace(0.0, 1.0, T)[:, None]
        q = np.sin(2.0 * t + 0.3 * k + np.arange(14)[None, :] * 0.1)
        q[:, 6] = q[:, 13] = (t[:, 0] > 0.5).astype(float)  # grippers close half-way
        out.append(Episode(qpos=q, qvel=np.gradient(q, axis=0), action=np.roll(q, -1, axis=0), task="synthetic",
                           seed=k, success=True, dt_s=0.02))  # fmt: skip
    return out


def _config() -> DatasetConfig:
    return DatasetConfig(horizon=8, tokens=IntentTokenConfig(max_tokens=8))


def test_samples_have_the_model_shapes_and_are_reproducible():
    ds = IntentDataset(_episodes(), _config(), seed=3)
    s = ds[17]
    assert s["state"].shape == (14,) and s["actions"].shape == (8, 14) and s["action_mask"].all()
    assert s["intent"].shape == (8, ds.intent_dim) and s["intent_mask"].dtype == torch.bool
    end = ds[T - 1]  # the last step: the chunk runs past the end and is masked there
    assert end["action_mask"].sum() == 1
    again = IntentDataset(_episodes(), _config(), seed=3)[17]
    assert all(torch.equal(s[k], again[k]) for k in s)
    ds.epoch = 1
    assert not torch.equal(ds[17]["intent"], s["intent"])  # a new epoch, new perturbations


def test_settled_samples_see_the_arms_at_rest_on_the_last_command():
    """``settle_probability``: the state a hand-over through the service leaves (the arms held
    the operator's last command through the pause); off, the measured."""
    # servos that trail their commands by 3 steps (the synthetic episodes' trail only one)
    episodes = [Episode(qpos=e.qpos, qvel=e.qvel, action=np.roll(e.qpos, -3, axis=0), task=e.task, seed=e.seed,
                        success=True, dt_s=e.dt_s) for e in _episodes()]  # fmt: skip
    for i in (3, 17, 28, 40, 70):  # 28: the grippers opening (commanded 1, measured 0)
        e, t = IntentDataset(episodes, _config())._index[i]
        ep = episodes[e]
        settled = IntentDataset(episodes, _config().model_copy(update={"settle_probability": 1.0}), seed=3)
        norm = settled.normalizer
        expected = ep.action[t - 1].copy()  # a gripper: the larger of measured and commanded
        expected[[6, 13]] = np.maximum(ep.qpos[t, [6, 13]], ep.action[t - 1, [6, 13]])
        torch.testing.assert_close(settled[i]["state"], torch.as_tensor(norm.state(expected), dtype=torch.float32))
        measured = IntentDataset(episodes, _config(), seed=3)[i]["state"]
        torch.testing.assert_close(measured, torch.as_tensor(norm.state(ep.qpos[t]), dtype=torch.float32))
        assert not torch.allclose(measured, settled[i]["state"])
        if t == 28:  # opening: the settled gripper is open, not the measured closed one
            assert expected[6] == expected[13] == 1.0 and ep.qpos[t, 6] == 0.0
    half = IntentDataset(episodes, _config().model_copy(update={"settle_probability": 0.5}), seed=3)
    moved = sum(not torch.equal(half[i]["state"], IntentDataset(episodes, _config(), seed=3)[i]["state"])
                for i in range(1, 120))  # fmt: skip
    assert 35 < moved < 85  # about half of the samples


def test_loss_decreases_and_a_run_resumes(tmp_path):
    eps = _episodes()
    cfg = TrainConfig(steps=60, batch_size=16, log_every=10, checkpoint_every=30, warmup_steps=5, learning_rate=3e-3)
    out = train(eps, tmp_path / "run", model_config=TINY, dataset_config=_config(), config=cfg, progress=False)
    rows = list(csv.DictReader((out / "loss.csv").open()))
    losses = [float(r["loss"]) for r in rows]
    assert losses[-1] < 0.6 * losses[0], losses
    assert (out / "loss.png").stat().st_size > 0
    model, ds_cfg, normalizer, step = load_policy_files(out)
    assert step == 60 and ds_cfg == _config() and model.config.horizon == 8
    cfg2 = cfg.model_copy(update={"steps": 80})
    train(eps, out, config=cfg2, resume=True, progress=False)
    rows = list(csv.DictReader((out / "loss.csv").open()))
    assert [int(r["step"]) for r in rows][-2:] == [70, 80]
    assert load_policy_files(out)[3] == 80


def test_the_train_command_writes_a_run(tmp_path, capsys):
    data = tmp_path / "data"
    for i, ep in enumerate(_episodes(2)):
        write_episode(episode_path(data, i), ep)
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "run"), "--steps", "3", "--batch-size", "4"]) == 0
    assert (tmp_path / "run" / "checkpoint.safetensors").exists()
    assert main(["train", "--data", str(tmp_path / "empty"), "--out", str(tmp_path / "r2")]) == 2


@pytest.mark.parametrize("task", ["transfer_cube"])
def test_the_collect_command_writes_successful_episodes(tmp_path, task, capsys):
    assert main(["collect", "--task", task, "--episodes", "1", "--out", str(tmp_path)]) == 0
    assert "1 transfer_cube episodes" in capsys.readouterr().out
    assert episode_path(tmp_path, 0).exists()


def test_a_trained_run_gives_chunks_in_the_robot_units_locally_and_over_zenoh(tmp_path):
    import socket

    import zenoh

    from policies.policy import Policy
    from policies.server import PolicyServer, RemotePolicy
    from policies.transport import peer_config

    eps = _episodes()
    cfg = TrainConfig(steps=5, batch_size=8, warmup_steps=1)
    out = train(eps, tmp_path / "run", model_config=TINY, dataset_config=_config(), config=cfg, progress=False)
    policy = Policy.from_run(out, seed=1)
    ep = eps[0]
    times = np.arange(20) * ep.dt_s
    chunk = policy(ep.qpos[19], ep.action[:20], times)
    assert chunk.shape == (8, 14) and np.isfinite(chunk).all()
    assert np.abs(chunk - ep.action.mean(0)).max() < 20 * ep.action.std(0).max() + 1  # de-normalised
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    server_s = zenoh.open(peer_config(listen=[endpoint]))
    client_s = zenoh.open(peer_config(connect=[endpoint]))
    try:
        server = PolicyServer(server_s, "tc", Policy.from_run(out, seed=1).infer_fn(), policy.metadata())
        remote = RemotePolicy(client_s, "tc", timeout_s=10.0)
        remote.wait_for_server()  # the sessions have only just connected
        np.testing.assert_allclose(remote({"state": ep.qpos[19], "intent": ep.action[:20], "intent_times_s": times}),
                                   chunk, atol=1e-5)  # same seed, same first draw  # fmt: skip
        assert remote.metadata()["model"]["horizon"] == 8
        server.close()
    finally:
        client_s.close()
        server_s.close()


def test_a_float16_checkpoint_is_half_the_size_and_loads_as_the_same_float32_model(tmp_path):
    cfg = TrainConfig(steps=2, batch_size=4, warmup_steps=1)
    full = train(_episodes(), tmp_path / "f32", model_config=TINY, dataset_config=_config(), config=cfg, progress=False)
    half = train(_episodes(), tmp_path / "f16", model_config=TINY, dataset_config=_config(),
                 config=cfg.model_copy(update={"save_dtype": "float16"}), progress=False)  # fmt: skip
    size32, size16 = ((p / "checkpoint.safetensors").stat().st_size for p in (full, half))
    assert size16 < 0.6 * size32
    m32, *_ = load_policy_files(full)
    m16, *_ = load_policy_files(half)
    for (k, a), (_, b) in zip(m32.state_dict().items(), m16.state_dict().items(), strict=True):
        assert b.dtype == a.dtype  # loaded back as the model's float32
        torch.testing.assert_close(b, a.to(torch.float16).to(a.dtype), rtol=0, atol=0, msg=k)  # same run, rounded
