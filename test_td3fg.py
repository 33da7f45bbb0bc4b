"""Behaviour tests of td3fg.py and demos.py: the equations as coded, the env plumbing, and short real runs.

Run: pytest -q test_td3fg.py
"""

import csv
import functools
import json
import math
import os
import re
import shutil
import socket
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

import demos
import td3fg

HAMMER = "AdroitHandHammer-v1"
DOOR = "AdroitHandDoor-v1"
# A run small enough for a test: tiny networks, a few hundred steps, 1-episode evaluations.
TINY = ["--hidden-sizes", "32", "32", "--bc-steps", "50", "--batch-size", "32", "--buffer-size", "5000",
        "--learning-starts", "200", "--eval-episodes", "1", "--log-every", "100", "--torch-threads", "1"]
# --bf16 needs oneDNN's bfloat16 matmuls (AVX-512 or AMX); on other CPUs td3fg.py refuses it, tested below
HAS_BF16 = td3fg.has_bf16_matmuls()
needs_bf16 = pytest.mark.skipif(not HAS_BF16, reason="this CPU has no bfloat16 matmuls in oneDNN (AVX-512 or AMX)")


def run(tmp_path, *flags, name="run"):
    tiny = TINY
    if "--algo" in flags and flags[flags.index("--algo") + 1] in ("td3", "ddpgfd", "sacfd"):
        tiny = [x for x in TINY if x not in ("--bc-steps", "50")]  # no generator to train
    td3fg.main(["--runs-dir", str(tmp_path), "--run-name", name, *tiny, *flags])
    return tmp_path / name


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# --- schedules, Eq. (7) and (9) ---------------------------------------------------------------------------
def test_schedule_at_0_t1_tmax_and_past():
    t_max, t1 = 1000, 500
    w = td3fg.schedule(0, t_max, t1, t1)
    assert (w.alpha, w.beta, w.eps, w.delta) == (1.0, 1.0, 1.0, 0.0)
    w = td3fg.schedule(250, t_max, t1, t1)
    assert (w.alpha, w.beta, w.eps, w.delta) == pytest.approx((0.5, 0.5, 0.75, 0.25))
    w = td3fg.schedule(t1, t_max, t1, t1)
    assert (w.alpha, w.beta, w.eps, w.delta) == pytest.approx((0.0, 0.0, 0.5, 0.5))
    for t in (t_max, 2 * t_max):
        w = td3fg.schedule(t, t_max, t1, t1)
        assert (w.alpha, w.beta, w.eps, w.delta) == (0.0, 0.0, 0.0, 1.0)


def test_schedule_t1_and_t2_are_separate():
    w = td3fg.schedule(300, 1000, 400, 600)
    assert w.alpha == pytest.approx(0.25) and w.beta == pytest.approx(0.5)


def test_schedule_floors_bound_alpha_and_eps_only():
    w = td3fg.schedule(1000, 1000, 500, 500, explore_floor=0.2, bc_floor=0.1)
    assert (w.alpha, w.beta, w.eps, w.delta) == pytest.approx((0.2, 0.0, 0.1, 0.9))
    w = td3fg.schedule(0, 1000, 500, 500, explore_floor=0.2, bc_floor=0.1)
    assert (w.alpha, w.eps) == (1.0, 1.0)  # floors never raise a weight above the paper's value


# --- OU noise, Eq. (5) ------------------------------------------------------------------------------------
def test_ou_reverts_to_its_mean_without_diffusion():
    x = np.array([1.0, -2.0])
    theta, mu, dt = 0.15, 0.3, 0.5
    for n in range(1, 201):
        x = td3fg.ou_step(x, np.random.default_rng(0), theta, mu, 0.0, dt)
    expected = mu + (np.array([1.0, -2.0]) - mu) * (1 - theta * dt) ** 200
    np.testing.assert_allclose(x, expected)
    assert np.all(np.abs(x - mu) < 1e-5)


def test_ou_stationary_spread_and_reset():
    rng = np.random.default_rng(0)
    theta, sigma, dt = 0.15, 0.2, 0.1
    x = td3fg.ou_reset(4000, 0.0)
    for _ in range(2000):  # about 30 relaxation times
        x = td3fg.ou_step(x, rng, theta, 0.0, sigma, dt)
    # Euler-Maruyama's stationary variance: sigma^2 dt / (1 - (1 - theta dt)^2)
    expected_std = math.sqrt(sigma**2 * dt / (1 - (1 - theta * dt) ** 2))
    assert abs(x.mean()) < 0.05
    assert x.std() == pytest.approx(expected_std, rel=0.05)
    np.testing.assert_array_equal(td3fg.ou_reset(3, 0.5), [0.5, 0.5, 0.5])


def test_ou_spread_over_an_adroit_episode_at_the_defaults():
    # the figures of README's OU row: from its reset, 200 steps (an Adroit episode) at the default flags
    args = td3fg.make_parser().parse_args([])
    rng = np.random.default_rng(2)
    x, stds = td3fg.ou_reset(20_000, args.ou_mu), []
    for _ in range(200):
        x = td3fg.ou_step(x, rng, args.ou_theta, args.ou_mu, args.ou_sigma, args.ou_dt)
        stds.append(x.std())
    r = 1 - args.ou_theta * args.ou_dt  # after k steps: var = sigma^2 dt (1 - r^(2k)) / (1 - r^2)
    assert stds[-1] == pytest.approx(math.sqrt(args.ou_sigma**2 * args.ou_dt * (1 - r**400) / (1 - r**2)),
                                     rel=0.02)
    assert stds[-1] == pytest.approx(0.245, abs=0.005)  # at the episode's end
    assert math.sqrt(np.mean(np.square(stds))) == pytest.approx(0.18, abs=0.005)  # RMS over the episode


def test_ou_increments_are_gaussian_with_variance_sigma2_dt():
    rng = np.random.default_rng(1)
    x0 = np.zeros(100_000)
    step = td3fg.ou_step(x0, rng, 0.15, 0.0, 0.2, 0.01)
    assert step.std() == pytest.approx(0.2 * 0.1, rel=0.02)


# --- exploration action, Eq. (7) ---------------------------------------------------------------------------
def test_exploration_action_is_eq7_for_fixed_noise():
    pi, ou, g = np.array([0.1, -0.2, 0.3]), np.array([0.05, 0.1, -0.4]), np.array([0.4, 0.2, -0.1])
    low, high = -np.ones(3), np.ones(3)
    w = td3fg.schedule(100, 1000, 500, 500)  # alpha = beta = 0.8
    a = td3fg.exploration_action(pi, ou, g, w, low, high)
    np.testing.assert_allclose(a, pi + 0.8 * ou + 0.8 * g)
    mixed = td3fg.exploration_action(pi, ou, g, w, low, high, generator_bias="mix")
    np.testing.assert_allclose(mixed, 0.2 * pi + 0.8 * ou + 0.8 * g)


def test_exploration_action_is_clipped_and_adds_g_on_top_of_pi():
    g = np.array([0.9, -0.9])
    w = td3fg.schedule(0, 1000, 500, 500)
    # once pi imitates G, Eq. (7) as written asks for about 2 * G(s): the bounds cut it
    a = td3fg.exploration_action(g, np.zeros(2), g, w, -np.ones(2), np.ones(2))
    np.testing.assert_array_equal(a, [1.0, -1.0])
    after = td3fg.exploration_action(np.array([0.3, 0.1]), np.ones(2), g, td3fg.schedule(500, 1000, 500, 500),
                                     -np.ones(2), np.ones(2))
    np.testing.assert_allclose(after, [0.3, 0.1])  # past T1 = T2 only pi(s) acts


# --- actor loss, Eq. (9) ------------------------------------------------------------------------------------
def test_actor_loss_is_eq9():
    pi = torch.tensor([[0.1, 0.2], [0.3, -0.4]])
    g = torch.tensor([[0.0, 0.0], [0.5, 0.0]])
    q1 = torch.tensor([10.0, -30.0])
    bc = ((0.1**2 + 0.2**2) + (0.2**2 + 0.4**2)) / 2
    w = td3fg.schedule(250, 1000, 500, 500)  # eps 0.75, delta 0.25
    loss, bc_term = td3fg.td3fg_actor_loss(pi, g, q1, w.eps, w.delta, q_norm=False)
    assert bc_term.item() == pytest.approx(bc)
    assert loss.item() == pytest.approx(0.75 * bc - 0.25 * (-10.0))
    loss, _ = td3fg.td3fg_actor_loss(pi, g, q1, w.eps, w.delta, q_norm=True)
    assert loss.item() == pytest.approx(0.75 * bc - 0.25 * (-10.0 / 20.0))


def test_q_norm_scale_is_detached():
    q1 = torch.tensor([2.0, 6.0], requires_grad=True)
    pi = torch.zeros(2, 1, requires_grad=True)
    loss, _ = td3fg.td3fg_actor_loss(pi, torch.zeros(2, 1), q1, 0.0, 1.0, q_norm=True)
    loss.backward()
    np.testing.assert_allclose(q1.grad.numpy(), [-1 / 8, -1 / 8])  # d(-mean q / 4)/dq, the 4 held fixed


def test_actor_update_at_t0_moves_pi_toward_g():
    torch.manual_seed(0)
    low, high = -np.ones(3, np.float32), np.ones(3, np.float32)
    actor = td3fg.Actor(5, 3, [32, 32], low, high)
    generator = td3fg.Actor(5, 3, [32, 32], low, high)
    critic = td3fg.TwinCritic(5, 3, [32, 32])
    opt = torch.optim.Adam(actor.parameters(), lr=1e-3)
    obs = torch.randn(64, 5)
    w = td3fg.schedule(0, 1000, 500, 500)
    distance = lambda: td3fg.bc_loss(actor(obs), generator(obs)).item()
    before = distance()
    for _ in range(20):
        loss, _ = td3fg.td3fg_actor_loss(actor(obs), generator(obs).detach(), critic(obs, actor(obs))[0],
                                         w.eps, w.delta, q_norm=True)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert distance() < 0.5 * before


# --- generator, Eq. (4) -------------------------------------------------------------------------------------
def test_generator_bc_loss_drops_on_a_shipped_dataset():
    env = td3fg.make_env(DOOR)
    demos = td3fg.load_demos("local/door/weak-v0", 100, 0, env)
    assert demos["obs"].shape == (20_000, 39) and demos["actions"].shape == (20_000, 28)
    obs, actions = torch.as_tensor(demos["obs"]), torch.as_tensor(demos["actions"])
    torch.manual_seed(0)
    g = td3fg.Actor(39, 28, [64, 64], env.action_space.low, env.action_space.high)
    with torch.no_grad():
        initial = td3fg.bc_loss(g(obs), actions).item()
    final = td3fg.train_generator(g, obs, actions, 300, 256, 1e-3, torch.Generator().manual_seed(0))
    assert final < 0.5 * initial


def test_num_demos_subsamples_by_seed():
    env = td3fg.make_env(HAMMER)
    a = td3fg.load_demos("local/hammer/weak-v0", 10, 0, env)
    b = td3fg.load_demos("local/hammer/weak-v0", 10, 0, env)
    c = td3fg.load_demos("local/hammer/weak-v0", 10, 1, env)
    assert len(a["returns"]) == 10 and a["obs"].shape == (2000, 46)
    np.testing.assert_array_equal(a["returns"], b["returns"])
    assert not np.array_equal(a["returns"], c["returns"])
    assert a["ref_scores"] == pytest.approx((-274.856578, 12794.134825156867))


# --- Adroit reward correction ---------------------------------------------------------------------------------
def d4rl_hammer_reward(u):
    """D4RL's hammer-v0 dense reward, computed from the simulator's state."""
    d = u.data
    hamm, palm = d.body("Object").xpos, d.site("S_grasp").xpos
    head, nail, goal = d.site("tool").xpos, d.site("S_target").xpos, d.site("nail_goal").xpos
    r = -0.1 * np.linalg.norm(palm - hamm) - np.linalg.norm(head - nail) - 10 * np.linalg.norm(nail - goal)
    r -= 1e-2 * np.linalg.norm(d.qvel)
    r += 2 if hamm[2] > 0.04 and head[2] > 0.04 else 0
    dist = np.linalg.norm(nail - goal)
    return r + (25 if dist < 0.02 else 0) + (75 if dist < 0.01 else 0)


def d4rl_door_reward(u):
    """D4RL's door-v0 dense reward, computed from the simulator's state."""
    d = u.data
    handle, palm = d.site("S_handle").xpos, d.site("S_grasp").xpos
    door = d.qpos[u.model.jnt_qposadr[u.model.joint("door_hinge").id]]
    r = -0.1 * np.linalg.norm(palm - handle) - 0.1 * (door - 1.57) ** 2 - 1e-5 * np.sum(d.qvel**2)
    return r + (2 if door > 0.2 else 0) + (8 if door > 1.0 else 0) + (10 if door > 1.35 else 0)


@pytest.mark.parametrize("env_id, d4rl_reward", [(HAMMER, d4rl_hammer_reward), (DOOR, d4rl_door_reward)])
def test_reward_correction_gives_d4rl_reward(env_id, d4rl_reward):
    env = td3fg.make_env(env_id)
    assert isinstance(env, td3fg.D4RLRewardCorrection)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(50):
        _, reward, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        assert reward == pytest.approx(d4rl_reward(env.unwrapped), abs=1e-9)


def test_reward_correction_off_by_flag_and_not_on_mujoco():
    assert not isinstance(td3fg.make_env(HAMMER, reward_correction=False), td3fg.D4RLRewardCorrection)
    assert not isinstance(td3fg.make_env("HalfCheetah-v5"), td3fg.D4RLRewardCorrection)


def test_fixed_env_source_is_detected():
    assert td3fg.PALM_REWARD_BUG.search("reward = 0.1 * np.linalg.norm(palm_pos - hamm_pos)")
    assert not td3fg.PALM_REWARD_BUG.search("reward = -0.1 * np.linalg.norm(palm_pos - hamm_pos)")


# --- TD3 pieces -----------------------------------------------------------------------------------------------
def test_td_target_bootstraps_through_truncation_not_termination():
    reward = torch.tensor([1.0, 1.0])
    next_q = torch.tensor([[5.0, 5.0], [3.0, 7.0]])  # (critics, batch)
    terminated = torch.tensor([0.0, 1.0])  # a truncated transition is stored with terminated = 0
    y = td3fg.td_target(reward, next_q, terminated, gamma=0.9)
    np.testing.assert_allclose(y.numpy(), [1.0 + 0.9 * 3.0, 1.0])


def test_td_target_is_clipped_at_q_max_only_from_above():
    reward = torch.tensor([1.0, 1.0, -50.0])
    next_q = torch.tensor([[5.0, 500.0, -100.0], [5.0, 400.0, -90.0]])
    y = td3fg.td_target(reward, next_q, torch.zeros(3), gamma=0.9, q_max=100.0)
    np.testing.assert_allclose(y.numpy(), [1.0 + 0.9 * 5.0, 100.0, -50.0 - 0.9 * 100.0])


def test_critic_loss_regresses_on_the_clipped_target_with_q_max():
    torch.manual_seed(0)
    actor = td3fg.Actor(4, 2, [16], -np.ones(2), np.ones(2))
    critic, critic_target = td3fg.TwinCritic(4, 2, [16]), td3fg.TwinCritic(4, 2, [16])
    batch = {"obs": torch.randn(8, 4), "actions": torch.rand(8, 2) * 2 - 1, "next_obs": torch.randn(8, 4),
             "rewards": torch.full((8,), 100.0), "terminations": torch.zeros(8)}
    args = td3fg.make_parser().parse_args(["--q-max", "-5"])  # below every target: y = -5 everywhere
    loss = td3fg.critic_loss(batch, actor, critic, critic_target, args)
    with torch.no_grad():
        expected = (critic(batch["obs"], batch["actions"]) + 5.0).pow(2).mean(dim=1).sum()
    torch.testing.assert_close(loss.detach(), expected)
    args.q_max = None
    assert td3fg.critic_loss(batch, actor, critic, critic_target, args).item() > 100.0 * loss.item()


def separate_critic(obs, act, layers):
    """One plain MLP critic, Q(s, a), from (weight, bias) pairs."""
    x = torch.cat([obs, act], -1)
    for j, (w, b) in enumerate(layers):
        x = x @ w + b
        x = torch.relu(x) if j < len(layers) - 1 else x
    return x.squeeze(-1)


def test_twin_critic_equals_two_separate_critics():
    torch.manual_seed(0)
    critic = td3fg.TwinCritic(4, 2, [16, 16])
    obs, act = torch.randn(8, 4), torch.randn(8, 2, requires_grad=True)
    q = critic(obs, act)
    for i in range(2):
        layers = [(w[i], b[i]) for w, b in zip(critic.weights, critic.biases)]
        torch.testing.assert_close(q[i], separate_critic(obs, act, layers))
    torch.testing.assert_close(critic(obs, act, num_critics=1)[0], q[0])
    assert not torch.equal(q[0], q[1])  # independently initialised


def test_twin_critic_gradients_equal_those_of_two_separate_critics():
    torch.manual_seed(0)
    critic = td3fg.TwinCritic(4, 2, [16, 16])
    obs, act, y = torch.randn(8, 4), torch.randn(8, 2), torch.randn(2, 8)
    (critic(obs, act) - y).pow(2).mean(dim=1).sum().backward()  # as critic_loss
    for i in range(2):
        layers = [(w[i].detach().clone().requires_grad_(), b[i].detach().clone().requires_grad_())
                  for w, b in zip(critic.weights, critic.biases)]
        (separate_critic(obs, act, layers) - y[i]).pow(2).mean().backward()
        for (w, b), w_twin, b_twin in zip(layers, critic.weights, critic.biases):
            torch.testing.assert_close(w_twin.grad[i], w.grad)
            torch.testing.assert_close(b_twin.grad[i], b.grad)


def test_flat_parameters_train_and_soft_update_as_separate_ones_do():
    torch.manual_seed(0)
    nets = [td3fg.TwinCritic(4, 2, [16, 16]) for _ in range(2)]
    nets[1].load_state_dict(nets[0].state_dict())
    targets = [td3fg.TwinCritic(4, 2, [16, 16]) for _ in range(2)]
    targets[1].load_state_dict(targets[0].state_dict())
    flat, flat_target = td3fg.flat_parameters(nets[1]), td3fg.flat_parameters(targets[1], grads=False)
    opts = [torch.optim.Adam(nets[0].parameters(), lr=1e-2), torch.optim.Adam([flat], lr=1e-2)]
    obs, act, y = torch.randn(8, 4), torch.randn(8, 2), torch.randn(2, 8)
    for _ in range(3):
        opts[0].zero_grad(set_to_none=True)
        flat.grad.zero_()
        for net, opt in zip(nets, opts):
            (net(obs, act) - y).pow(2).mean(dim=1).sum().backward()
            opt.step()
        with torch.no_grad():
            for p, tp in zip(nets[0].parameters(), targets[0].parameters()):
                tp.lerp_(p, 0.1)
        td3fg.soft_update(flat_target, flat, 0.1)
    for separate, flattened in ((nets[0], nets[1]), (targets[0], targets[1])):
        for a, b in zip(separate.parameters(), flattened.parameters()):
            torch.testing.assert_close(a, b)
    assert flat.grad.abs().sum() > 0
    torch.testing.assert_close(flat.grad, torch.cat([p.grad.reshape(-1) for p in nets[0].parameters()]))


def test_replay_buffer_wraps_and_returns_what_was_stored():
    rb = td3fg.ReplayBuffer(3, 2, 1, "cpu")
    for i in range(5):
        rb.add(np.full(2, i), np.full(1, -i), float(i), np.full(2, i + 1), i == 4, False)
    assert rb.size == 3 and rb.pos == 2
    batch = rb.get(torch.tensor([0, 1, 2]))
    np.testing.assert_array_equal(batch["rewards"].numpy(), [3.0, 4.0, 2.0])
    np.testing.assert_array_equal(batch["terminations"].numpy(), [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(batch["next_obs"][:, 0].numpy(), [4.0, 5.0, 3.0])


def test_tensor_buffer_samples_what_a_numpy_buffer_holds_at_the_same_indices():
    rng = np.random.default_rng(0)
    rb, ref = td3fg.ReplayBuffer(50, 3, 2, "cpu"), {k: [] for k in td3fg.ReplayBuffer.FIELDS}
    for i in range(50):
        row = dict(obs=rng.normal(size=3), actions=rng.normal(size=2), rewards=rng.normal(),
                   next_obs=rng.normal(size=3), terminations=float(i % 7 == 0), ends=float(i % 7 == 0),
                   generator_actions=rng.normal(size=2))
        rb.add(row["obs"], row["actions"], row["rewards"], row["next_obs"], bool(row["terminations"]), False,
               row["generator_actions"])
        for k, v in row.items():
            ref[k].append(v)
    idx = torch.randint(0, 50, (64,), generator=torch.Generator().manual_seed(0))
    _, batch, _ = rb.sample(64, torch.Generator().manual_seed(0))
    for k in td3fg.ReplayBuffer.FIELDS:
        expected = np.asarray(ref[k], dtype=np.float32)[idx.numpy()]
        np.testing.assert_array_equal(batch[k].numpy(), expected, err_msg=k)
        np.testing.assert_array_equal(rb.get(idx)[k].numpy(), expected, err_msg=k)


# --- real runs --------------------------------------------------------------------------------------------------
def test_short_run_writes_eval_csv_tensorboard_and_args(tmp_path, capsys):
    run_dir = run(tmp_path, "--env-id", HAMMER, "--total-timesteps", "500", "--eval-every", "200")
    rows = read_csv(run_dir / "eval.csv")
    assert [int(r["step"]) for r in rows] == [200, 400, 500]  # every --eval-every and at the end
    assert all(float(r["normalized"]) == pytest.approx(100 * (float(r["return_mean"]) + 274.856578)
                                                       / (12794.134825156867 + 274.856578)) for r in rows)
    assert list(run_dir.glob("events.out.tfevents.*"))
    saved = json.loads((run_dir / "args.json").read_text())
    assert saved["args"]["seed"] == 0 and "torch" in saved["versions"]
    commit = saved["versions"]["td3fg_commit"]  # None only outside a git checkout
    assert commit is None or re.fullmatch(r"[0-9a-f]{40}(\+changes)?", commit)
    out = capsys.readouterr().out
    assert "generator:" in out and "BC loss" in out and out.count("steps/s") == 3
    assert all(np.isfinite(float(r["q1_start"])) and np.isfinite(float(r["value_start"])) for r in rows)


class Forever:
    """An env stepped past its end: +1 a step, never terminates (what a time-limited episode would go on to)."""

    def step(self, action):
        return np.zeros(3), 1.0, False, True, {}


def test_value_of_start_is_the_discounted_return_and_goes_on_past_a_time_limit():
    act = lambda obs: torch.zeros(1)
    # a terminated episode: its own discounted rewards, nothing added
    assert td3fg.value_of_start([1.0, 2.0, 4.0], False, Forever(), act, np.zeros(3), 0.5) == 1 + 1 + 1
    # a truncated one goes on until gamma^t < 1 %: +1 for ever is worth 1 / (1 - gamma) = 100, within 1 %
    rewards = [1.0] * 200
    value = td3fg.value_of_start(rewards, True, Forever(), act, np.zeros(3), 0.99)
    assert len(rewards) == 459 and 0.99 * 100 < value < 100  # 0.99^458 >= 0.01 > 0.99^459


def test_replay_stores_real_final_obs_and_termination_not_truncation(tmp_path):
    # Walker2d falls (termination) and Adroit only times out (truncation after 200 steps)
    for env_id in ("Walker2d-v5", HAMMER):
        run_dir = run(tmp_path, "--env-id", env_id, "--total-timesteps", "450", "--eval-every", "450",
                      "--learning-starts", "1000", name=env_id)
        rb = torch.load(run_dir / "checkpoint.pt", weights_only=False)["replay_buffer"]["data"]
        continues = (rb["next_obs"][:-1] == rb["obs"][1:]).all(dim=1)
        if env_id == HAMMER:
            assert rb["terminations"].sum() == 0
            assert (~continues).nonzero().flatten().tolist() == [199, 399]  # a reset after each time limit
        else:
            ends = (~continues).nonzero().flatten()
            assert len(ends) > 0 and rb["terminations"][ends].all()  # every reset followed a fall
            assert rb["terminations"].sum() == len(ends) + rb["terminations"][-1]


def test_buffer_keeps_the_generators_action_for_every_state_demos_included(tmp_path):
    run_dir = run(tmp_path, "--env-id", HAMMER, "--total-timesteps", "300", "--eval-every", "300",
                  "--demo-replay", "50", "--learning-starts", "100")
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    env = td3fg.make_env(HAMMER)
    generator = td3fg.Actor(46, 26, [32, 32], env.action_space.low, env.action_space.high)
    generator.load_state_dict(ckpt["generator"])
    data = ckpt["replay_buffer"]["data"]
    assert len(data["obs"]) == 350  # 50 demo rows, then 300 agent rows
    with torch.no_grad():
        torch.testing.assert_close(data["generator_actions"], generator(data["obs"]), rtol=0, atol=1e-5)


def test_bf16_and_denormal_settings_are_restored_after_a_run(tmp_path):
    bf16 = ["--bf16"] if HAS_BF16 else []  # the denormal setting is made and restored in every run
    run(tmp_path, "--env-id", "Pendulum-v1", "--algo", "td3", "--total-timesteps", "50", *bf16, "--no-save-model",
        "--hidden-sizes", "8", "8")
    assert torch.backends.mkldnn.matmul.fp32_precision == "none"
    tiny = torch.tensor([1e-40])
    assert (tiny * 1.0).item() != 0.0  # denormals are no longer flushed


def test_same_seed_gives_same_losses_and_returns(tmp_path):
    flags = ["--env-id", DOOR, "--total-timesteps", "400", "--eval-every", "400"]
    a, b = run(tmp_path, *flags, name="a"), run(tmp_path, *flags, name="b")
    load = lambda d: torch.load(d / "checkpoint.pt", weights_only=False)
    for key in ("actor", "critic", "generator"):
        for (name, x), y in zip(load(a)[key].items(), load(b)[key].values()):
            torch.testing.assert_close(x, y, rtol=0, atol=0, msg=name)
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_time"} for r in rows]
    assert strip(read_csv(a / "eval.csv")) == strip(read_csv(b / "eval.csv"))


def test_resume_continues_exactly(tmp_path):
    flags = ["--runs-dir", str(tmp_path), *TINY, "--env-id", HAMMER, "--total-timesteps", "700",
             "--eval-every", "300", "--seed", "1"]
    td3fg.main([*flags, "--run-name", "full"])
    stop_at_first_checkpoint([*flags, "--run-name", "cut"])  # as if killed right after step 300's checkpoint
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert [int(r["step"]) for r in read_csv(cut / "eval.csv")] == [300]
    td3fg.main(["--resume", str(cut)])
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_time"} for r in rows]
    resumed, uninterrupted = read_csv(cut / "eval.csv"), read_csv(full / "eval.csv")
    assert [int(r["step"]) for r in resumed] == [300, 600, 700]
    assert strip(resumed) == strip(uninterrupted)
    a, b = (torch.load(d / "checkpoint.pt", weights_only=False) for d in (cut, full))
    assert a["step"] == b["step"] == 700
    for key in ("actor", "critic"):
        for (name, x), y in zip(a[key].items(), b[key].values()):
            torch.testing.assert_close(x, y, rtol=0, atol=0, msg=name)
    torch.testing.assert_close(a["replay_buffer"]["data"]["obs"], b["replay_buffer"]["data"]["obs"])


def stop_at_first_checkpoint(argv):
    """Run td3fg.main until it has written its first checkpoint, then stop it as a kill would."""

    class Stop(Exception):
        pass

    original = td3fg.save_checkpoint

    def save_then_stop(path, state):
        original(path, state)
        raise Stop

    td3fg.save_checkpoint = save_then_stop
    try:
        with pytest.raises(Stop):
            td3fg.main(argv)
    finally:
        td3fg.save_checkpoint = original


# --- bad input: one line on stderr, exit code 2, nothing written ------------------------------------------------
@pytest.mark.parametrize("flags, message", [
    (["--env-id", "NoSuchEnv-v0"], "unknown env id 'NoSuchEnv-v0'"),
    (["--dataset", "local/nothing/here-v0"], "dataset 'local/nothing/here-v0' not found under"),
    (["--env-id", DOOR, "--dataset", "local/hammer/weak-v0"], "has observation shape (46,) but"),
    (["--num-demos", "101"], "--num-demos 101 is more than the 100 episodes"),
    (["--total-timesteps", "0"], "--total-timesteps must be positive"),
    # conflicting method flags and values out of range
    (["--algo", "td3", "--q-filter"], "--algo td3 does not use --q-filter"),
    (["--algo", "td3", "--bc-floor", "0.25"], "--algo td3 does not use --bc-floor"),  # given at its default
    (["--algo", "sacfd", "--n-step", "5"], "--algo sacfd does not use --n-step"),
    (["--algo", "ddpgfd", "--policy-delay", "3"], "--algo ddpgfd does not use --policy-delay"),
    (["--algo", "sacfd", "--q-max", "2000"], "--algo sacfd does not use --q-max"),
    (["--algo", "td3fg", "--exploration-noise", "ou"], "--algo td3fg does not use --exploration-noise"),
    (["--algo", "sacfd", "--bc-steps", "10"], "--algo sacfd does not use --bc-steps"),
    (["--algo", "td3", "--num-demos", "10"], "--algo td3 does not use --num-demos"),
    (["--algo", "td3", "--dataset", "local/hammer/weak-v0"], "--algo td3 uses no demonstrations"),
    (["--dataset", "none"], "--algo td3fg needs demonstrations"),
    (["--t1", "0"], "--t1 must lie in (0, Tmax=100000]"),
    (["--t2", "200000"], "--t2 must lie in (0, Tmax=100000]"),
    (["--num-demos", "0"], "--num-demos must be positive"),
    (["--num-demos", "-3"], "--num-demos must be positive"),
    (["--demo-replay", "30000"], "--demo-replay 30000 is more than the 20000 demo transitions"),
    (["--gamma", "1"], "--gamma must lie in (0, 1), got 1.0"),  # would never finish value_of_start
    (["--tau", "0"], "--tau must lie in (0, 1], got 0.0"),
    (["--policy-delay", "0"], "--policy-delay must be at least 1, got 0"),  # would divide by 0
    (["--log-every", "0"], "--log-every must be at least 1, got 0"),
    (["--eval-episodes", "0"], "--eval-episodes must be at least 1, got 0"),
    (["--batch-size", "0"], "--batch-size must be at least 1, got 0"),
    (["--hidden-sizes", "256", "0"], "--hidden-sizes must be at least 1, got [256, 0]"),
    (["--actor-lr", "-0.0001"], "--actor-lr must be positive, got -0.0001"),  # Adam's own ValueError otherwise
    (["--algo", "sacfd", "--pretrain-steps", "-1"], "--pretrain-steps must be 0 or more, got -1"),
    (["--device", "nosuchdevice"], "--device nosuchdevice cannot be used: "),
    (["--algo", "td3", "--env-id", "CartPole-v1"], "CartPole-v1 has no continuous (Box) action space"),
    (["--algo", "td3", "--env-id", "PointMaze_UMaze-v3"], "PointMaze_UMaze-v3 has observation space Dict("),
])
def test_bad_input_gives_one_line_error(tmp_path, capsys, flags, message):
    with pytest.raises(SystemExit) as exit_info:
        td3fg.main(["--runs-dir", str(tmp_path / "runs"), *flags])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("td3fg.py: error: ") and message in err
    assert not (tmp_path / "runs").exists()


def test_bf16_on_a_cpu_without_bfloat16_matmuls_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    if HAS_BF16:  # pretend to be such a CPU (an AVX2-only one, say)
        monkeypatch.setattr(td3fg, "has_bf16_matmuls", lambda: False)
    with pytest.raises(SystemExit) as exit_info:
        td3fg.main(["--runs-dir", str(tmp_path / "runs"), "--bf16"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.strip() == ("td3fg.py: error: --bf16 needs --device cpu on a CPU with bfloat16 "
                                               "support in oneDNN (AVX-512 or AMX)")
    assert not (tmp_path / "runs").exists()


def test_plot_py_reads_a_bf16_runs_args_on_a_cpu_without_bfloat16_matmuls(tmp_path, monkeypatch):
    import benchmarks.plot
    monkeypatch.setattr(td3fg, "has_bf16_matmuls", lambda: False)
    (tmp_path / "args.json").write_text(json.dumps({"args": {"bf16": True, "total_timesteps": 1000}}))
    args = benchmarks.plot.run_args(tmp_path)  # the machine checks are td3fg.py's, for a run it starts
    assert args.bf16 and args.t_max == 1000


def test_an_env_that_fails_to_build_is_a_one_line_error(monkeypatch):
    def broken(env_id):  # as FetchReach-v4 with this install's mujoco: an assert inside the env's constructor
        raise AssertionError

    monkeypatch.setattr(td3fg.gym, "make", broken)
    message = r"^FetchReach-v4 is registered but cannot be made here \(AssertionError\)$"
    with pytest.raises(td3fg.UserError, match=message):
        td3fg.make_env("FetchReach-v4")


def test_missing_dataset_error_says_where_it_looked_and_how_to_get_one(capsys):
    with pytest.raises(SystemExit):
        td3fg.main(["--dataset", "D4RL/hammer/human-v2"])
    err = capsys.readouterr().err
    assert str(td3fg.DATA_ROOT) in err and "local/hammer/weak-v0" in err and "demos.py download" in err


def test_resume_of_a_folder_without_checkpoint(tmp_path, capsys):
    (tmp_path / "eval.csv").write_text("step\n")
    before = listing(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        td3fg.main(["--resume", str(tmp_path)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no checkpoint.pt" in err
    assert listing(tmp_path) == before


def test_resume_refuses_changed_flags(tmp_path, capsys):
    run_dir = run(tmp_path, "--env-id", DOOR, "--total-timesteps", "200", "--eval-every", "200")
    with pytest.raises(SystemExit):
        td3fg.main(["--resume", str(run_dir), "--bc-floor", "0.3"])
    assert "--bc-floor 0.3 (saved 0.25)" in capsys.readouterr().err


def test_resume_applies_flags_given_at_their_default_value(tmp_path):
    # a run of 750 steps with --bc-floor 0, resumed to the default budget and the default floor
    parser = td3fg.make_parser()
    saved = vars(parser.parse_args(["--total-timesteps", "750", "--bc-floor", "0"]))
    (tmp_path / "args.json").write_text(json.dumps({"args": saved}))
    (tmp_path / "checkpoint.pt").touch()
    argv = ["--resume", str(tmp_path), "--total-timesteps", "100000", "--bc-floor", "0.25", "--force"]
    args = td3fg.resume_args(parser, parser.parse_args(argv), td3fg.given_flags(argv), tmp_path)
    assert args.total_timesteps == 100_000 and args.bc_floor == 0.25


@pytest.mark.parametrize("env_id", sorted(td3fg.DEFAULT_DATASETS))
def test_every_env_has_a_shipped_dataset_that_fits_it(env_id):
    env = td3fg.make_env(env_id)
    demos = td3fg.load_demos(td3fg.DEFAULT_DATASETS[env_id], 100, 0, env)
    assert demos["obs"].shape[1:] == env.observation_space.shape
    assert demos["actions"].shape[1:] == env.action_space.shape
    assert len(demos["returns"]) == 100


# --- demos.py ---------------------------------------------------------------------------------------------------
@pytest.fixture
def data_root(tmp_path, monkeypatch):
    """A data root holding copies of two shipped datasets, so that the tests never write into data/."""
    root = tmp_path / "data"
    for task in ("hammer", "door"):
        shutil.copytree(td3fg.DATA_ROOT / "local" / task, root / "local" / task)
    shutil.copy(td3fg.DATA_ROOT / "local" / "namespace_metadata.json", root / "local")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def demos_error(capsys, *argv):
    with pytest.raises(SystemExit) as exit_info:
        demos.main(list(argv))
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("demos.py: error: ")
    return err


def hdf5_returns(path):
    """Episode returns and successes read straight from a Minari HDF5 file, without Minari."""
    with h5py.File(path) as f:
        episodes = [f[k] for k in f]
        return (np.array([ep["rewards"][()].sum() for ep in episodes]),
                np.array([ep["infos"]["success"][()].any() for ep in episodes]))


def test_demos_list_shows_each_dataset(data_root, capsys):
    demos.main(["list"])
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2
    assert lines[0].split()[:3] == ["local/door/weak-v0", "AdroitHandDoor-v1", "100"] and "20,000" in lines[0]


def test_an_empty_minari_datasets_path_is_the_shipped_data(monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", "")  # `MINARI_DATASETS_PATH= python td3fg.py`: as if unset
    assert td3fg.data_root() == td3fg.DATA_ROOT and "local/hammer/weak-v0" in td3fg.local_datasets()


def test_a_data_root_minari_cannot_list_gives_one_line_errors(tmp_path, monkeypatch, capsys):
    """A root that holds another root (data/data/local/...) makes minari.list_local_datasets raise."""
    shutil.copytree(td3fg.DATA_ROOT / "local" / "door", tmp_path / "data" / "local" / "door")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    assert demos_error(capsys, "list").startswith(f"demos.py: error: the datasets under {tmp_path} cannot be listed")
    with pytest.raises(SystemExit) as exit_info:
        td3fg.main(["--env-id", DOOR, "--runs-dir", str(tmp_path / "runs")])
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2 and len(err.splitlines()) == 1
    assert "dataset 'local/door/weak-v0' not found" in err and "none readable" in err


def test_demos_stats_match_an_independent_count(data_root, capsys, tmp_path):
    demos.main(["stats", "local/hammer/weak-v0", "--plot", str(tmp_path / "h.png")])
    row = capsys.readouterr().out.splitlines()[2].strip("| ").split(" | ")
    returns, success = hdf5_returns(data_root / "local/hammer/weak-v0/data/main_data.hdf5")
    assert row[:4] == ["local/hammer/weak-v0", "AdroitHandHammer-v1", "100", "20,000"]
    assert [float(x) for x in row[4:8]] == pytest.approx(
        [returns.mean(), returns.std(), returns.max(), returns.min()], abs=0.05)
    assert row[8] == f"{success.mean():.0%}"
    assert float(row[9]) == pytest.approx(100 * (returns.mean() + 274.856578) / (12794.134825 + 274.856578), abs=0.05)
    assert (tmp_path / "h.png").stat().st_size > 1000


def test_demos_subsample_is_seeded_and_loads_in_td3fg(data_root):
    for out, seed in (("local/door/a-v0", 3), ("local/door/b-v0", 3), ("local/door/c-v0", 4)):
        demos.main(["subsample", "local/door/weak-v0", "--episodes", "7", "--seed", str(seed), "--out", out])
    r = {k: hdf5_returns(data_root / f"local/door/{k}-v0/data/main_data.hdf5")[0] for k in "abc"}
    assert len(r["a"]) == 7
    np.testing.assert_array_equal(r["a"], r["b"])
    assert not np.array_equal(r["a"], r["c"])
    demo = td3fg.load_demos("local/door/a-v0", 7, 0, td3fg.make_env(DOOR))
    np.testing.assert_allclose(np.sort(demo["returns"]), np.sort(r["a"]), rtol=1e-6)
    all_returns = hdf5_returns(data_root / "local/door/weak-v0/data/main_data.hdf5")[0]
    assert np.isin(np.round(r["a"], 3), np.round(all_returns, 3)).all()
    assert demo["ref_scores"] == pytest.approx((-56.512833, 2880.5693087298737))


def test_demos_download_offline_says_so_in_one_line(data_root, capsys, monkeypatch):
    def no_network(*args, **kwargs):
        raise socket.gaierror("Name or service not known")

    monkeypatch.setattr(demos.socket, "getaddrinfo", no_network)
    err = demos_error(capsys, "download", "D4RL/door/human-v2", "--out", "local/door/human-v0")
    assert "cannot reach the Minari hub" in err and "local/door/weak-v0" in err
    assert not (data_root / "local/door/human-v0").exists()


def test_demos_download_keeps_a_seeded_subsample(data_root, monkeypatch):
    """The download path with the hub replaced by a local copy: what it keeps is the subsample."""
    import minari

    def fake_download(dataset_id):
        shutil.copytree(data_root / "local/hammer/weak-v0", Path(os.environ["MINARI_DATASETS_PATH"]) / dataset_id)

    monkeypatch.setattr(demos, "hub_reachable", lambda: True)
    monkeypatch.setattr(minari, "download_dataset", fake_download)
    demos.main(["download", "D4RL/hammer/human-v2", "--episodes", "5", "--seed", "2", "--out", "local/hammer/h5-v0"])
    demos.main(["subsample", "local/hammer/weak-v0", "--episodes", "5", "--seed", "2", "--out", "local/hammer/s5-v0"])
    read = lambda k: hdf5_returns(data_root / f"local/hammer/{k}-v0/data/main_data.hdf5")[0]
    np.testing.assert_array_equal(read("h5"), read("s5"))


def test_demos_collect_writes_episodes_that_match_a_rerollout(data_root, tmp_path):
    run_dir = run(tmp_path, "--env-id", DOOR, "--total-timesteps", "300", "--eval-every", "300")
    ckpt = str(run_dir / "checkpoint.pt")
    demos.main(["collect", "--checkpoint", ckpt, "--episodes", "2", "--noise", "0.3", "--seed", "5",
                "--out", "local/door/collected-v0"])
    dataset = td3fg.open_dataset("local/door/collected-v0")
    episodes = list(dataset.iterate_episodes())
    assert len(episodes) == 2 and all(len(e.rewards) == 200 for e in episodes)
    assert dataset.storage.metadata["ref_min_score"] == pytest.approx(-56.512833)
    actor, env = demos.load_actor(ckpt, None)
    assert isinstance(env, td3fg.D4RLRewardCorrection)  # collected with the corrected reward
    rng = np.random.default_rng(5)
    again = [demos.rollout(actor, env, 5 + i, 0.3, rng) for i in range(2)]
    for e, b in zip(episodes, again):
        assert float(np.sum(e.rewards)) == pytest.approx(sum(b.rewards), rel=1e-9)
        assert len(e.infos["success"]) == 200
    td3fg.load_demos("local/door/collected-v0", 2, 0, td3fg.make_env(DOOR))


def test_demos_collect_rolls_out_a_sacfd_actor_deterministically(data_root, tmp_path):
    run_dir = run(tmp_path, "--env-id", DOOR, "--algo", "sacfd", "--pretrain-steps", "5", "--num-demos", "5",
                  "--total-timesteps", "300", "--eval-every", "300")
    ckpt = str(run_dir / "checkpoint.pt")
    demos.main(["collect", "--checkpoint", ckpt, "--episodes", "1", "--noise", "0.0", "--out",
                "local/door/sac-v0"])
    actor, env = demos.load_actor(ckpt, None)
    assert isinstance(actor, td3fg.GaussianActor)
    episode = next(td3fg.open_dataset("local/door/sac-v0").iterate_episodes())
    with torch.no_grad():  # no noise: the actions are tanh(mean) of the trained actor, as its evaluation acts
        expected = actor(torch.as_tensor(episode.observations[:-1], dtype=torch.float32)).numpy()
    np.testing.assert_allclose(episode.actions, expected, atol=1e-5)


@pytest.mark.parametrize("argv, message", [
    (["stats", "local/none/here-v0"], "dataset 'local/none/here-v0' not found under"),
    (["subsample", "local/none/here-v0", "--out", "local/x/y-v0"], "not found under"),
    (["subsample", "local/door/weak-v0", "--out", "local/door/weak-v0"], "already exists"),
    (["subsample", "local/door/weak-v0", "--episodes", "101", "--out", "local/x/y-v0"], "more than the 100"),
    (["subsample", "local/door/weak-v0", "--episodes", "0", "--out", "local/x/y-v0"], "must be positive"),
    (["collect", "--checkpoint", "nowhere/checkpoint.pt", "--out", "local/x/y-v0"], "not a td3fg.py checkpoint"),
    (["collect", "--checkpoint", "nowhere/checkpoint.pt", "--out", "local/x/y"], "not a Minari dataset id"),
    (["subsample", "local/door/weak-v0", "--out", "local/x/y z-v0"], "not a Minari dataset id"),
])
def test_demos_bad_input_leaves_nothing_behind(data_root, capsys, argv, message):
    before = sorted(p.relative_to(data_root) for p in data_root.rglob("*"))
    assert message in demos_error(capsys, *argv)
    assert sorted(p.relative_to(data_root) for p in data_root.rglob("*")) == before


def test_demos_collect_refuses_a_checkpoint_of_another_env(data_root, tmp_path, capsys):
    run_dir = run(tmp_path, "--env-id", DOOR, "--total-timesteps", "200", "--eval-every", "200")
    err = demos_error(capsys, "collect", "--checkpoint", str(run_dir / "checkpoint.pt"), "--env-id", HAMMER,
                      "--out", "local/x/y-v0")
    assert "trained on AdroitHandDoor-v1, not AdroitHandHammer-v1" in err
    assert not (data_root / "local/x").exists()


# --- baselines and ablations (issue: every method of Sections VI and VII is a flag) ------------------------------
def small_buffer_with_demos():
    """Capacity 8: 3 demo transitions (one episode) in fixed slots, then room for 5 agent transitions."""
    demo = {"obs": np.zeros((3, 1)), "actions": np.zeros((3, 1)), "rewards": np.array([1.0, 2.0, 3.0]),
            "next_obs": np.arange(1, 4).reshape(3, 1), "terminations": np.zeros(3), "ends": np.array([0, 0, 1.0])}
    return td3fg.ReplayBuffer(8, 1, 1, "cpu", fixed=demo, prioritized=True)


def test_demos_stay_in_the_buffer_after_it_wraps():
    rb = small_buffer_with_demos()
    for i in range(12):
        rb.add(np.full(1, 10 + i), np.zeros(1), 10.0 + i, np.full(1, 11 + i), False, False)
    assert rb.size == 8 and rb.num_fixed == 3
    np.testing.assert_array_equal(rb.data["rewards"][:3].numpy(), [1.0, 2.0, 3.0])
    # 12 agent transitions through 5 slots: the newest five, written in the wrapped order
    np.testing.assert_array_equal(rb.data["rewards"][3:].numpy(), [20.0, 21.0, 17.0, 18.0, 19.0])
    assert rb.newest() == 4 and rb.following(torch.tensor([7]))[0] == 3


def test_ddpgfd_n_step_target_stops_at_episode_end_newest_transition_and_wraps():
    rb = small_buffer_with_demos()
    gamma = 0.5
    for i, (r, end) in enumerate([(1.0, False), (1.0, True), (4.0, False), (8.0, False), (16.0, False),
                                  (32.0, False)]):
        rb.add(np.full(1, i), np.zeros(1), r, np.full(1, 100 + i), False, end)
    # slots 3..7 hold agent transitions 1..5 (transition 0 was overwritten); slot 3 holds transition 5
    nstep = td3fg.n_step_returns(rb, torch.tensor([0, 1, 4, 5, 6]), n=3, gamma=gamma)
    expected = [1 + 0.5 * 2 + 0.25 * 3,  # demo episode, three steps
                2 + 0.5 * 3,  # stops at the demo episode's end
                1.0,  # transition 1 ended its episode
                4 + 0.5 * 8 + 0.25 * 16,  # three steps in the agent's episode
                8 + 0.5 * 16 + 0.25 * 32]  # wraps from slot 7 to slot 3 and stops at the newest transition
    np.testing.assert_allclose(nstep["returns"].numpy(), expected)
    np.testing.assert_allclose(nstep["discount"].numpy(), [0.125, 0.25, 0.5, 0.125, 0.125])
    np.testing.assert_array_equal(nstep["next_obs"][:, 0].numpy(), [3, 3, 101, 104, 105])


def test_ddpgfd_priorities_and_their_update_in_a_run(tmp_path):
    p = td3fg.ddpgfd_priorities(torch.tensor([0.5, -2.0]), torch.tensor([[1.0, 1.0], [0.0, 3.0]]),
                                torch.tensor([1.0, 0.0]), lambda_actor=0.1, eps=1e-3, eps_demo=1.0)
    np.testing.assert_allclose(p.numpy(), [0.25 + 0.1 * 2 + 1e-3 + 1.0, 4.0 + 0.1 * 9 + 1e-3])
    run_dir = run(tmp_path, "--algo", "ddpgfd", "--env-id", DOOR, "--total-timesteps", "300", "--eval-every",
                  "300", "--pretrain-steps", "20", "--num-demos", "5")
    rb = torch.load(run_dir / "checkpoint.pt", weights_only=False)["replay_buffer"]
    demo_p = rb["priorities"][: rb["num_fixed"]]
    assert rb["num_fixed"] == 1000 and (demo_p >= 1.0).all()  # every demo keeps its bonus eps_D
    assert (rb["priorities"] != 1.0).sum() > 100  # sampled transitions got their TD-error priority


def test_ddpgfd_critic_loss_is_one_step_plus_weighted_n_step():
    torch.manual_seed(0)
    low, high = -np.ones(1, np.float32), np.ones(1, np.float32)
    actor, critic = td3fg.Actor(2, 1, [8], low, high), td3fg.TwinCritic(2, 1, [8], num_critics=1)
    batch = {"obs": torch.randn(4, 2), "actions": torch.randn(4, 1), "rewards": torch.randn(4),
             "next_obs": torch.randn(4, 2), "terminations": torch.tensor([0.0, 1.0, 0.0, 0.0])}
    nstep = {"returns": torch.randn(4), "next_obs": torch.randn(4, 2), "discount": torch.full((4,), 0.9**3),
             "terminations": torch.tensor([0.0, 1.0, 1.0, 0.0])}
    weights = torch.tensor([1.0, 0.5, 0.25, 1.0])
    loss, td = td3fg.ddpgfd_critic_loss(batch, nstep, actor, critic, critic, 0.9, 0.7, weights)
    q_at = lambda o: critic(o, actor(o))[0]
    q = critic(batch["obs"], batch["actions"])[0]
    y1 = batch["rewards"] + 0.9 * (1 - batch["terminations"]) * q_at(batch["next_obs"])
    yn = nstep["returns"] + 0.9**3 * (1 - nstep["terminations"]) * q_at(nstep["next_obs"])
    expected = (weights * ((q - y1) ** 2 + 0.7 * (q - yn) ** 2)).mean()
    torch.testing.assert_close(loss, expected)
    torch.testing.assert_close(td, (q - y1).detach())


def test_sac_entropy_tuned_target_and_temperature():
    y = td3fg.sac_target(torch.tensor([1.0, 1.0]), torch.tensor([[2.0, 5.0], [3.0, 4.0]]),
                         torch.tensor([-1.0, 0.5]), torch.tensor([0.0, 1.0]), gamma=0.9, alpha=0.2)
    np.testing.assert_allclose(y.numpy(), [1 + 0.9 * (2.0 + 0.2), 1.0])
    log_alpha = torch.zeros(1, requires_grad=True)
    td3fg.sac_alpha_loss(log_alpha, torch.tensor([1.0, 1.0]), target_entropy=-2.0).backward()
    assert log_alpha.grad.item() > 0  # entropy -log pi = -1 is above the target -2: alpha goes down
    low, high = -2 * np.ones(3, np.float32), 2 * np.ones(3, np.float32)
    actor = td3fg.GaussianActor(4, 3, [16], low, high)
    action, log_prob = actor.sample(torch.randn(100, 4))
    assert action.abs().max() <= 2.0 and log_prob.shape == (100,) and torch.isfinite(log_prob).all()


def test_q_filter_keeps_bc_only_where_the_generator_looks_better():
    mask = td3fg.q_filter_mask(torch.tensor([3.0, 1.0, 2.0]), torch.tensor([1.0, 2.0, 2.0]))
    np.testing.assert_array_equal(mask.numpy(), [1.0, 0.0, 0.0])
    pi, g = torch.zeros(3, 2), torch.ones(3, 2)
    _, bc = td3fg.td3fg_actor_loss(pi, g, torch.zeros(3), 1.0, 0.0, False, mask)
    assert bc.item() == pytest.approx(2.0 / 3)  # Eq. (13): the batch mean of the masked distances


def test_ablation_switches_change_only_their_weight():
    args = td3fg.make_parser().parse_args([])
    td3fg.check_args(args, set())
    t = args.t_max // 4
    full = td3fg.td3fg_weights(t, args)
    for flags, changed in ((["--no-bc-loss"], {"eps": 0.0, "delta": 1.0}), (["--no-generator-noise"], {"beta": 0.0}),
                           (["--no-ou-noise"], {"alpha": 0.0}),
                           (["--schedule", "constant"], {"alpha": 1.0, "beta": 1.0, "eps": 1.0, "delta": 0.0})):
        a = td3fg.make_parser().parse_args(flags)
        td3fg.check_args(a, set())
        assert vars(td3fg.td3fg_weights(t, a)) == {**vars(full), **changed}


def test_the_default_eps_stops_at_the_bc_floor_and_bc_floor_0_is_the_papers_schedule():
    for flags, eps_end in (([], 0.25), (["--bc-floor", "0"], 0.0)):
        args = td3fg.make_parser().parse_args(flags)
        td3fg.check_args(args, set())
        w = td3fg.td3fg_weights(args.t_max, args)
        assert (w.eps, w.delta) == (eps_end, 1.0 - eps_end)
        w = td3fg.td3fg_weights(args.t_max // 2, args)  # above the floor, the paper's linear decay
        assert (w.eps, w.delta) == (0.5, 0.5)


@pytest.mark.parametrize("argv, expected", [
    ([], (0.005, 3e-4, 3e-4)), (["--algo", "td3"], (0.005, 3e-4, 3e-4)),
    (["--algo", "ddpgfd"], (0.001, 1e-4, 1e-3)), (["--algo", "sacfd"], (0.001, 1e-4, 1e-3)),  # DDPG's rates
    (["--algo", "ddpgfd", "--tau", "0.005", "--critic-lr", "3e-4"], (0.005, 1e-4, 3e-4))])
def test_rates_default_to_td3s_and_to_ddpgs_for_the_pretraining_methods(argv, expected):
    args = td3fg.make_parser().parse_args(argv)
    td3fg.check_args(args, set())
    assert (args.tau, args.actor_lr, args.critic_lr) == expected


def test_bc_finetune_starts_at_the_generators_weights(tmp_path):
    run_dir = run(tmp_path, "--algo", "bc-finetune", "--env-id", DOOR, "--total-timesteps", "100",
                  "--eval-every", "100", "--learning-starts", "1000")
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    for (name, a), g in zip(ckpt["actor"].items(), ckpt["generator"].values()):
        torch.testing.assert_close(a, g, rtol=0, atol=0, msg=name)
    rows = read_csv(run_dir / "eval.csv")
    assert float(rows[0]["return_mean"]) == pytest.approx(json.loads((run_dir / "generator.json").read_text())
                                                          ["return_mean"])


def test_bc_is_the_generator_evaluated(tmp_path):
    run_dir = run(tmp_path, "--algo", "bc", "--env-id", DOOR)
    rows = read_csv(run_dir / "eval.csv")
    assert [int(r["step"]) for r in rows] == [0]
    assert float(rows[0]["return_mean"]) == pytest.approx(json.loads((run_dir / "generator.json").read_text())
                                                          ["return_mean"])


SAC_RATES = ["--tau", "0.005", "--actor-lr", "3e-4", "--critic-lr", "1e-3"]  # CleanRL's, not SACfD's DDPG ones


@pytest.mark.parametrize("algo, steps, extra", [("td3", "8000", []),
                                               pytest.param("td3", "8000", ["--bf16"], marks=needs_bf16),
                                               ("sacfd", "5000", ["--dataset", "none", *SAC_RATES])],
                         ids=["td3", "td3-bf16", "sac"])
def test_td3_and_sac_learn_pendulum(tmp_path, algo, steps, extra):
    flags = ["--algo", algo, "--env-id", "Pendulum-v1", "--total-timesteps", steps, "--learning-starts", "1000",
             "--eval-every", steps, "--eval-episodes", "5", "--hidden-sizes", "64", "64", "--batch-size", "128",
             "--torch-threads", "1", "--runs-dir", str(tmp_path), "--run-name", algo, "--no-save-model", *extra]
    td3fg.main(flags)
    last = read_csv(tmp_path / algo / "eval.csv")[-1]
    final = float(last["return_mean"])
    if algo == "sacfd":  # SAC's Q also counts entropy bonuses: no return to hold it against
        assert last["q1_start"] == last["value_start"] == ""
    else:  # the critic has learned the sign and the order of the start states' value (-109 against -178)
        assert 0.25 < float(last["q1_start"]) / float(last["value_start"]) < 4
    env = td3fg.make_env("Pendulum-v1")
    random_return = np.mean([random_episode(env, seed) for seed in range(100, 105)])
    assert random_return < -900 and final > random_return + 500


def random_episode(env, seed):
    env.reset(seed=seed)
    env.action_space.seed(seed)
    ret, done = 0.0, False
    while not done:
        _, r, terminated, truncated, _ = env.step(env.action_space.sample())
        ret, done = ret + r, terminated or truncated
    return ret


ABLATIONS = [[], ["--q-filter"], ["--demo-replay", "300"], ["--no-bc-loss"], ["--no-generator-noise"],
             ["--no-ou-noise"], ["--schedule", "constant"], ["--generator-bias", "mix"], ["--no-q-norm"],
             ["--bc-floor", "0.1", "--explore-floor", "0.1"]]


@pytest.mark.parametrize("env_id", sorted(td3fg.DEFAULT_DATASETS))
@pytest.mark.parametrize("flags", ABLATIONS, ids=lambda f: " ".join(f) or "default")
def test_every_ablation_runs_on_every_env(tmp_path, flags, env_id):
    run_dir = run(tmp_path, "--env-id", env_id, "--total-timesteps", "150", "--eval-every", "150",
                  "--learning-starts", "100", "--num-demos", "5", *flags)
    assert [int(r["step"]) for r in read_csv(run_dir / "eval.csv")] == [150]


@pytest.mark.parametrize("env_id", sorted(td3fg.DEFAULT_DATASETS))
@pytest.mark.parametrize("algo", td3fg.ALGOS)
def test_every_method_runs_on_every_env(tmp_path, env_id, algo):
    extra = ["--pretrain-steps", "5"] if algo in ("ddpgfd", "sacfd") else []
    extra += [] if algo == "td3" else ["--num-demos", "3"]
    run_dir = run(tmp_path, "--algo", algo, "--env-id", env_id, "--total-timesteps", "150", "--eval-every",
                  "150", "--learning-starts", "100", *extra)
    rows = read_csv(run_dir / "eval.csv")
    assert [int(r["step"]) for r in rows] == ([0] if algo == "bc" else [150])
    has_d4rl_scores = env_id.startswith("AdroitHand")  # the MuJoCo datasets carry none
    assert bool(rows[0]["normalized"]) == has_d4rl_scores  # TD3, which loads no demos, included


# --- robustness: resume, corrupt checkpoints, kills, non-finite losses -------------------------------------------
def listing(folder):
    return sorted((p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in folder.iterdir())


def refused_resume(run_dir, capsys):
    """Resume RUN_DIR, expecting a refusal; check that it is one line, exit code 2, and changes nothing."""
    before = listing(run_dir)
    with pytest.raises(SystemExit) as exit_info:
        td3fg.main(["--resume", str(run_dir), "--total-timesteps", "600"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and listing(run_dir) == before
    return err


def test_resume_of_a_truncated_checkpoint_is_refused_and_changes_nothing(tmp_path, capsys):
    run_dir = run(tmp_path, "--env-id", DOOR, "--total-timesteps", "400", "--eval-every", "200")
    data = (run_dir / "checkpoint.pt").read_bytes()
    (run_dir / "checkpoint.pt").write_bytes(data[: len(data) // 2])
    assert "checkpoint.pt cannot be read" in refused_resume(run_dir, capsys)


def test_resume_of_a_checkpoint_of_another_format_is_refused_and_changes_nothing(tmp_path, capsys):
    run_dir = run(tmp_path, "--env-id", DOOR, "--total-timesteps", "200", "--eval-every", "200")
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert ckpt["format"] == td3fg.CHECKPOINT_FORMAT
    del ckpt["format"]  # as written before formats were numbered
    torch.save(ckpt, run_dir / "checkpoint.pt")
    assert "has format 1, this td3fg.py reads 2" in refused_resume(run_dir, capsys)


def test_resume_with_changed_flags_needs_force_and_a_new_budget_keeps_tmax(tmp_path, capsys):
    run_dir = run(tmp_path, "--env-id", DOOR, "--total-timesteps", "200", "--eval-every", "200")
    before = listing(run_dir)
    with pytest.raises(SystemExit):
        td3fg.main(["--resume", str(run_dir), "--bc-floor", "0.3", "--gamma", "0.9"])
    err = capsys.readouterr().err
    assert "--bc-floor 0.3 (saved 0.25), --gamma 0.9 (saved 0.99)" in err and "--force" in err
    assert listing(run_dir) == before
    td3fg.main(["--resume", str(run_dir), "--total-timesteps", "400", "--eval-every", "100"])
    saved = json.loads((run_dir / "args.json").read_text())["args"]
    assert saved["total_timesteps"] == 400 and saved["t_max"] == 200 and saved["t1"] == 100
    assert [int(r["step"]) for r in read_csv(run_dir / "eval.csv")] == [200, 300, 400]
    td3fg.main(["--resume", str(run_dir), "--total-timesteps", "500", "--bc-floor", "0.3", "--force"])
    assert json.loads((run_dir / "args.json").read_text())["args"]["bc_floor"] == 0.3


def test_eval_every_beyond_the_budget_warns_and_evaluates_at_the_end(tmp_path, capsys):
    import benchmarks.plot

    run_dir = run(tmp_path, "--env-id", DOOR, "--total-timesteps", "250", "--eval-every", "10000")
    assert "warning: --eval-every 10000 is beyond the budget" in capsys.readouterr().err
    assert [int(r["step"]) for r in read_csv(run_dir / "eval.csv")] == [250]
    assert benchmarks.plot.run_args(run_dir).eval_every == 10000  # plot.py reads the finished run quietly
    assert capsys.readouterr().err == ""


def test_a_non_finite_loss_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        run(tmp_path, "--env-id", DOOR, "--total-timesteps", "1000", "--eval-every", "200", "--log-every", "50",
            "--learning-starts", "200", "--critic-lr", "1e30", "--actor-lr", "1e30")
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "non-finite" in err and "qf_loss" in err and len(err.splitlines()) == 1
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert ckpt["step"] == 200 and all(torch.isfinite(v).all() for v in ckpt["critic"].values())


def test_a_run_killed_with_sigkill_resumes_with_nothing_lost_or_doubled(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    run_dir = tmp_path / "killed"
    cmd = [sys.executable, "td3fg.py", "--runs-dir", str(tmp_path), "--run-name", "killed", *TINY,
           "--env-id", HAMMER, "--total-timesteps", "1200", "--eval-every", "200"]
    proc = subprocess.Popen(cmd, cwd=Path(td3fg.__file__).parent, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (run_dir / "checkpoint.pt").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    time.sleep(0.3)  # somewhere after the first checkpoint: between evals, or in the middle of one
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = torch.load(run_dir / "checkpoint.pt", weights_only=False)["step"]
    assert killed_at < 1200
    td3fg.main(["--resume", str(run_dir)])
    steps = [int(r["step"]) for r in read_csv(run_dir / "eval.csv")]
    assert steps == [200, 400, 600, 800, 1000, 1200]
    assert torch.load(run_dir / "checkpoint.pt", weights_only=False)["step"] == 1200


# --- benchmarks/sweep.py and benchmarks/plot.py ------------------------------------------------------------------
def sweep_args(tmp_path, *extra):
    config = " ".join(TINY[:-2]) + " --eval-every 200"  # the runner sets the threads
    return ["--envs", DOOR, "--seeds", "0", "1", "--config", "tiny", config, "--config", "tiny-paper",
            config + " --no-q-norm", "--total-timesteps", "400", "--runs-dir", str(tmp_path / "runs"),
            "--parallel", "2", *extra]


def test_sweep_runs_the_grid_skips_finished_runs_and_resumes_stopped_ones(tmp_path, capsys):
    import benchmarks.sweep as sweep

    # one cell of the grid was stopped at its first checkpoint, as if the machine went down
    args = sweep.make_parser().parse_args(sweep_args(tmp_path))
    stopped_dir, stopped_argv = next((d, a) for d, a in sweep.jobs(args) if d.name == "door__tiny__s1")
    stop_at_first_checkpoint(stopped_argv)
    assert sweep.main(sweep_args(tmp_path, "--publish", str(tmp_path / "published"))) == 0
    assert "0 runs finished, 4 to run" in capsys.readouterr().out
    runs = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert runs == ["door__tiny-paper__s0", "door__tiny-paper__s1", "door__tiny__s0", "door__tiny__s1"]
    for name in runs:
        assert [int(r["step"]) for r in read_csv(tmp_path / "runs" / name / "eval.csv")] == [200, 400]
    assert "resumed" in (stopped_dir / "stdout.log").read_text()
    assert json.loads((tmp_path / "runs/door__tiny-paper__s1/args.json").read_text())["args"]["q_norm"] is False
    published = tmp_path / "published" / "door__tiny__s0"
    assert sorted(p.name for p in published.iterdir()) == ["args.json", "eval.csv", "generator.json", "stdout.log"]
    assert sweep.main(sweep_args(tmp_path)) == 0
    assert "4 runs finished, 0 to run" in capsys.readouterr().out
    # runs published but missing from --runs-dir (run on another machine) are not run again over their copy
    shutil.rmtree(tmp_path / "runs")
    before = (published / "eval.csv").read_text()
    assert sweep.main(sweep_args(tmp_path, "--publish", str(tmp_path / "published"))) == 0
    assert "0 runs finished, 0 to run, 4 skipped as finished in" in capsys.readouterr().out
    assert not (tmp_path / "runs").exists() and (published / "eval.csv").read_text() == before


def test_sweep_takes_a_config_of_one_flag(tmp_path, capsys):
    import benchmarks.sweep as sweep

    # the docstring's own example: a FLAGS of one flag, which argparse would take for an option of sweep.py
    assert sweep.main(["--envs", DOOR, "--seeds", "0", "--config", "plain", "", "--config", "paper", "--no-q-norm",
                       "--runs-dir", str(tmp_path), "--dry-run"]) == 0
    commands = capsys.readouterr().out.splitlines()[1:]
    assert [c.split("--run-name ")[1] for c in commands] == ["door__plain__s0 --torch-threads 1",
                                                             "door__paper__s0 --torch-threads 1 --no-q-norm"]


def test_sweep_says_why_a_run_failed(tmp_path, capsys):
    import benchmarks.sweep as sweep

    assert sweep.main(["--envs", "NoSuchEnv-v0", "--seeds", "0", "--config", "plain", "", "--runs-dir",
                       str(tmp_path)]) == 1
    out = capsys.readouterr().out
    assert "failed: nosuchenv__plain__s0" in out and "nosuchenv__plain__s0: td3fg.py: error: unknown env id" in out


def test_sweep_on_ray_if_installed(tmp_path):
    ray = pytest.importorskip("ray")
    try:
        import benchmarks.sweep as sweep

        assert sweep.main(sweep_args(tmp_path, "--ray-address", "local")) == 0
    finally:
        ray.shutdown()


def test_bootstrap_ci_is_the_percentile_interval_of_resampled_seed_means():
    import benchmarks.plot

    values = [1.0, 5.0, 3.0, 8.0]
    rng = np.random.default_rng(0)  # the definition, one resample at a time
    means = [rng.choice(values, len(values)).mean() for _ in range(2000)]
    assert benchmarks.plot.bootstrap_ci(values) == (4.25, np.percentile(means, 2.5), np.percentile(means, 97.5))
    assert benchmarks.plot.bootstrap_ci([7.0]) == (7.0, 7.0, 7.0)


def test_plot_writes_curves_and_a_table_with_bootstrap_cis(tmp_path, capsys):
    import benchmarks.plot

    for seed, returns in ((0, [1.0, 5.0, 3.0, 4.0]), (1, [2.0, 6.0, 5.0, 6.0]), (2, [0.0, 1.0, 2.0, 8.0])):
        d = tmp_path / f"hammer__td3fg__s{seed}"
        d.mkdir()
        td3fg.write_eval_csv(d / "eval.csv", [td3fg.eval_row(1000 * (i + 1), r, 0.0, 0.5, None)
                                              for i, r in enumerate(returns)])
        (d / "generator.json").write_text(json.dumps({"return_mean": 10.0 * seed}))
        # env_id: normalized scores from its D4RL references; total_timesteps: Tmax, and bc_floor (saved by every
        # td3fg.py run), for the eps x BC column
        saved = {"env_id": HAMMER, "total_timesteps": 4000, "eval_every": 1000, "bc_floor": 0.0}
        (d / "args.json").write_text(json.dumps({"args": saved}))
        (d / "stdout.log").write_text("".join(
            f"step {1000 * (i + 1):>8} |   90 steps/s | return {r:9.1f} +-     0.0 | success  50% | "
            f"qf_loss 1.0 actor_loss 0.5 bc_loss {0.1 * (i + 1):.3g} q1 {100 * (i + 1)}\n" for i, r in enumerate(returns)))
    benchmarks.plot.main([str(tmp_path), "--out", str(tmp_path / "out")])
    assert (tmp_path / "out" / "hammer.png").stat().st_size > 1000
    out = capsys.readouterr().out.splitlines()
    # the last column: eps x BC distance at 3k, the one eval in [0.6, 1) Tmax: (1 - 3000 / 4000) * 0.3
    assert "| hammer__td3fg__s2 | 4k, 8, 50% | 8, 50% | 0.4 -> 0.4 | 400 -> 400 | 0.075 |" in out
    assert "| hammer__td3fg__s0 | 2k, 5, 50% | 4, 50% | 0.2 -> 0.4 | 200 -> 400 | 0.075 |" in out
    row = next(line for line in out if line.startswith("| hammer | td3fg")).strip("| ").split(" | ")
    assert row[:4] == ["hammer", "td3fg", "3", "4,000"]
    # per seed: final 4, 6, 8; mean of the last three evals 4, 5.67, 3.67; best 5, 6, 8
    assert row[4].startswith("6 [") and row[5].startswith("4 [") and row[6].startswith("6 [")
    low, high = (float(x) for x in row[4][row[4].index("[") + 1:-1].split(", "))
    assert 4 <= low <= 6 <= high <= 8  # the bootstrap interval of the final returns
    norm = " / ".join(f"{td3fg.normalized_score(x, (-274.856578, 12794.134825156867)):.1f}" for x in (6, 40 / 9, 19 / 3))
    assert row[7:] == ["6", "50%", "50%", norm, "10"]  # IQM, success final and last 3, D4RL-normalized, generator
    assert not (tmp_path / "out" / "hammer-critic.png").exists()  # no q1_start in these runs: no critic check


def test_tally_table_compares_each_seed_with_the_same_seed_of_the_default():
    import benchmarks.plot

    def runs(finals, order):  # one eval per seed; the dict in ORDER, as run folders load from several roots
        return {seed: {"step": np.array([1000.0]), "return_mean": np.array([finals[seed]]),
                       "success": np.array([0.0]), "normalized": np.array([np.nan])} for seed in order}

    default = [10.0, 20.0, 30.0, 40.0, 50.0, 60.0]
    groups = {("hammer", "qnorm-bcfloor0.25"): runs(default, range(6)),
              ("hammer", "other"): runs([11.0, 0.0, 0.0, 41.0, 0.0, 61.0], [3, 4, 5, 0, 1, 2]),
              ("hammer", "far"): runs([x + 1000 for x in default], range(6)),
              ("hammer", "three"): runs(default, range(3))}  # three seeds: no tallies
    rows = [row.strip("| ").split(" | ") for row in benchmarks.plot.tally_table(groups).splitlines()[2:]]
    assert [row[:3] for row in rows] == [["hammer", n, config] for n in ("5", "6")
                                         for config in ("far", "other", "qnorm-bcfloor0.25")]
    assert [row[5] for row in rows] == ["5 / 0", "2 / 3", "–", "6 / 0", "3 / 3", "–"]  # seeds 0, 3 (and 5) ahead
    gap = benchmarks.plot.bootstrap_ci([x + 1000 for x in default])[1] - benchmarks.plot.bootstrap_ci(default)[2]
    assert rows[3][6] == f"apart by {gap:.0f}" and rows[4][6].startswith("overlapping by ")  # final CIs
    assert benchmarks.plot.tally_table({("hammer", "three"): runs(default, range(3))}) == ""  # nothing printed
    # another baseline: each config against "far", 1000 above the default on every seed
    rows = [row.strip("| ").split(" | ") for row in benchmarks.plot.tally_table(groups, "far").splitlines()[2:]]
    assert [row[5] for row in rows] == ["–", "0 / 5", "0 / 5", "–", "0 / 6", "0 / 6"]


def test_plot_says_when_no_config_is_the_baseline_of_its_tallies(tmp_path, capsys, monkeypatch):
    import benchmarks.plot

    monkeypatch.setattr(benchmarks.plot, "save_figures", lambda *args, **kwargs: [])  # the tables alone
    for config, final in (("mine", 10.0), ("other", 20.0)):
        for seed in range(4):
            (tmp_path / f"hammer__{config}__s{seed}").mkdir()
            td3fg.write_eval_csv(tmp_path / f"hammer__{config}__s{seed}" / "eval.csv",
                                 [td3fg.eval_row(1000, final + seed, 0.0, 0.0, None)])
    benchmarks.plot.main([str(tmp_path), "--out", str(tmp_path / "out")])
    out, err = capsys.readouterr()
    assert "| hammer | 4 | other |" in out and "no config 'qnorm-bcfloor0.25' with more than three seeds" in err
    benchmarks.plot.main([str(tmp_path), "--out", str(tmp_path / "out"), "--baseline", "mine"])
    out, err = capsys.readouterr()
    assert err == "" and [row.split(" | ")[5] for row in out.splitlines() if row.startswith("| hammer | 4 |")] == \
        ["–", "4 / 0"]


def test_plot_only_keeps_the_runs_whose_env_and_config_match(tmp_path, capsys):
    import benchmarks.plot

    for name in ("hammer__td3fg__s0", "hammer__td3__s0", "door__td3fg__s0"):
        (tmp_path / name).mkdir()
        td3fg.write_eval_csv(tmp_path / name / "eval.csv", [td3fg.eval_row(1000, 1.0, 0.0, 0.0, None)])
    benchmarks.plot.main([str(tmp_path), "--out", str(tmp_path / "out"), "--only", "*__td3fg"])
    rows = [line.split(" | ")[:2] for line in capsys.readouterr().out.splitlines() if line.startswith("| ")]
    assert ["| door", "td3fg"] in rows and ["| hammer", "td3fg"] in rows and ["| hammer", "td3"] not in rows
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["door.png", "hammer.png"]
    with pytest.raises(SystemExit, match="matching ant__"):
        benchmarks.plot.main([str(tmp_path), "--out", str(tmp_path / "out"), "--only", "ant__*"])


def test_plot_sets_the_critics_estimate_beside_the_true_value(tmp_path, capsys):
    import benchmarks.plot

    d = tmp_path / "door__td3fg__s0"
    d.mkdir()
    # (return, success, Q1(s0), true value): the critic overestimates 2x, then 4x as the policy fails
    evals = [(10.0, 0.5, 200.0, 100.0), (30.0, 0.9, 600.0, 300.0), (5.0, 0.0, 400.0, 100.0)]
    td3fg.write_eval_csv(d / "eval.csv", [td3fg.eval_row(1000 * (i + 1), r, 0.0, succ, None, q, v)
                                          for i, (r, succ, q, v) in enumerate(evals)])
    older = tmp_path / "door__td3fg__s1"  # the same config's seed from before the check: left out of it
    older.mkdir()
    td3fg.write_eval_csv(older / "eval.csv", [td3fg.eval_row(1000 * (i + 1), 1.0, 0.0, 0.0, None) for i in range(3)])
    benchmarks.plot.main([str(tmp_path), "--out", str(tmp_path / "out")])
    assert (tmp_path / "out" / "door-critic.png").stat().st_size > 1000
    out = capsys.readouterr().out
    assert "| door__td3fg__s0 | 2k, 90%, 600 / 300 | 0%, 400 / 100 | 3 of 3 |" in out
    assert "door__td3fg__s1 |" not in out.split("evals with Q1(s0) above the true value")[1]


def test_results_readme_tables_are_what_plot_py_prints_from_the_committed_runs(tmp_path, capsys, monkeypatch):
    import benchmarks.plot

    # the tables are checked here, the figures by test_plot_writes_curves_and_a_table_with_bootstrap_cis; drawing
    # them took nine tenths of this test's time
    monkeypatch.setattr(benchmarks.plot, "save_figures", lambda *args, **kwargs: [])
    results = td3fg.PROJECT_DIR / "results"
    readme = (results / "README.md").read_text()
    # (roots, markers, whole): whole tables appear as printed; the more-seeds tables quote some of the rows
    for roots, markers, whole in ((["runs"], ("<!-- main table -->", "<!-- losses table -->"), True),
                                  (["q-bias/runs"], ("<!-- critic table -->",), True),
                                  (["1m"], ("<!-- 1m table -->", "<!-- 1m losses table -->",
                                            "<!-- 1m critic table -->"), True),
                                  (["1m", "1m-bf16"], ("<!-- 1m bf16 table -->", "<!-- 1m bf16 door table -->"),
                                   False),
                                  (["1m-avx512", "1m-bf16"], ("<!-- 1m avx512 door table -->",), False),
                                  (["runs", "more-seeds"], ("<!-- more-seeds table -->",), False),
                                  (["runs", "more-seeds", "more-seeds-amd"], ("<!-- more-seeds-amd table -->",),
                                   False),
                                  (["runs", "more-seeds", "more-seeds-amd", "more-seeds-bconly-amd"],
                                   ("<!-- bconly table -->", "<!-- adroit tallies -->"), False),
                                  # the later Hammer and Door seeds in one run of plot.py: each env's rows and
                                  # tallies are its own, and the extra config's rows fall between the checked ones
                                  (["runs", "more-seeds", "more-seeds-amd", "more-seeds-bconly-amd",
                                    "more-seeds-hammer-amd", "more-seeds-bconly-hammer-amd", "more-seeds-door-amd",
                                    "more-seeds-bconly-door-amd"],
                                   ("<!-- more-seeds-hammer-amd table -->", "<!-- more-seeds-hammer-amd tallies -->",
                                    "<!-- more-seeds-door-amd table -->", "<!-- more-seeds-door-amd tallies -->",
                                    "<!-- bconly hammer table -->", "<!-- bconly hammer tallies -->",
                                    "<!-- bconly door table -->", "<!-- bconly door tallies -->"), False),
                                  # Door at eighteen seeds: a run of its own, the union above having fifteen
                                  (["runs", "more-seeds", "more-seeds-amd", "more-seeds-bconly-amd",
                                    "more-seeds-door-amd", "more-seeds-bconly-door-amd", "more-seeds-door18-amd"],
                                   ("<!-- door18 table -->", "<!-- door18 tallies -->"), False),
                                  # twenty seeds on Hammer and on Door, every root of both: the default's and the
                                  # blend's Hammer rows are the same with BC loss only's between them
                                  (["runs", "more-seeds", "more-seeds-amd", "more-seeds-bconly-amd",
                                    "more-seeds-hammer-amd", "more-seeds-bconly-hammer-amd", "more-seeds-hammer20-amd",
                                    "more-seeds-bconly-hammer20-amd", "more-seeds-door-amd",
                                    "more-seeds-bconly-door-amd", "more-seeds-door18-amd", "more-seeds-door20-amd"],
                                   ("<!-- hammer20 table -->", "<!-- hammer20 tallies -->",
                                    "<!-- bconly hammer20 table -->", "<!-- bconly hammer20 tallies -->",
                                    "<!-- door20 table -->", "<!-- door20 tallies -->"), False),
                                  (["runs", "more-seeds-walker2d-amd"],
                                   ("<!-- walker2d table -->", "<!-- walker2d tallies -->"), False),
                                  # five seeds on HalfCheetah and on Ant in one run: each env's rows are its own,
                                  # BC loss only's between the default's and the blend's
                                  (["runs", "more-seeds-halfcheetah-amd", "more-seeds-ant-amd",
                                    "more-seeds-bconly-mujoco-amd"],
                                   ("<!-- halfcheetah5 table -->", "<!-- halfcheetah5 tallies -->",
                                    "<!-- ant5 table -->", "<!-- ant5 tallies -->",
                                    "<!-- bconly mujoco5 table -->", "<!-- bconly mujoco5 tallies -->"), False),
                                  (["runs", "more-seeds", "more-seeds-amd", "more-seeds-bconly-amd", "bf16"],
                                   ("<!-- bf16 table -->", "<!-- bf16 halfcheetah table -->",
                                    "<!-- bf16 ant table -->"), False),
                                  (["runs", "more-seeds-walker2d-amd", "bf16"],
                                   ("<!-- bf16 walker2d table -->",), False)):
        benchmarks.plot.main([str(results / root) for root in roots] + ["--out", str(tmp_path)])
        printed = capsys.readouterr().out
        for marker in markers:
            table = readme.split(marker)[1].split("<!-- end -->")[0].strip()
            if whole:
                assert table and table in printed, marker
            else:  # each row exactly as printed and in printed order (`in` on an iterator consumes it)
                printed_lines = iter(printed.splitlines())
                assert table and all(row in printed_lines for row in table.splitlines()), marker


def test_readme_flags_table_lists_every_flag_of_the_parser_with_its_default():
    readme = (td3fg.PROJECT_DIR / "README.md").read_text()
    table = readme.split("\n## Flags\n")[1].split("\n## ")[0]
    default_of = {}  # a row: | `--flag` (or `--flag` / `--no-flag`) | default | what it does |
    for row in table.splitlines():
        if row.startswith("| `--"):
            names, default = row.split(" | ")[:2]
            default_of.update((name, default) for name in re.findall(r"`(--[a-z0-9-]+)`", names))
    actions = {option: action for action in td3fg.make_parser()._actions for option in action.option_strings
               if option.startswith("--") and option != "--help"}
    assert default_of.keys() == actions.keys(), (sorted(actions.keys() - default_of.keys()),
                                                 sorted(default_of.keys() - actions.keys()))
    for option, action in actions.items():
        value = action.default
        if value is None:
            continue  # derived from other flags (--t-max, --t1, --tau, ...): the table says from what
        expected = ({True: "on", False: "off"}[value] if isinstance(value, bool)
                    else " ".join(map(str, value)) if isinstance(value, list) else str(value))
        assert default_of[option] == expected, option


@functools.cache  # read each linked file once, not once per link to it
def heading_anchors(path):
    """GitHub's anchors of a markdown file's headings: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)  # a "#" in a code block is no heading
    return {re.sub(r"[^\w\- ]", "", line.lstrip("#").strip().lower()).replace(" ", "-")
            for line in text.splitlines() if line.startswith("#")}


@pytest.mark.parametrize("doc", ["README.md", "results/README.md"])
def test_the_docs_links_to_files_and_headings_resolve(doc):
    path = td3fg.PROJECT_DIR / doc
    for target, anchor in re.findall(r"\]\(([^)#\s]*)(?:#([^)\s]+))?\)", path.read_text()):
        if target.startswith(("http://", "https://")):
            continue
        assert (path.parent / target).exists(), target
        if anchor:
            assert anchor in heading_anchors(path.parent / target if target else path), (target, anchor)
