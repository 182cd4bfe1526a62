"""Records the fixture of the differential test of bex's SAC update against Stable-Baselines3's.

  record_sb3_fixture.py NOISE OUT.npz

SB3's SAC on Hopper-v4 (MlpPolicy with a [32, 32] net_arch, every other setting SB3's default,
seed SEED): its initial weights; COLLECT transitions of its own warm-up (uniform actions, terminal
ones included), read back from its replay buffer as SB3 stores them; then UPDATES consecutive
calls of SB3's own `SAC.train(gradient_steps=1, batch_size=BATCH)`, patched in two places only:
`ReplayBuffer.sample` returns fixed batch indices (drawn here with numpy), and
`torch.distributions.Normal.rsample` returns loc + eps * scale (torch's own formula) with eps the
standard normal noise that bex's `Sac::update` draws in the same order (NOISE, written by
`cargo run --example sac_noise`). After every update: SB3's three losses and the alpha it used,
every parameter (actor, critics, target critics, log alpha) and every Adam moment, in bex's
layout (host-trainer/src/nn.rs: the actor one flat buffer of [out, in] weights and biases with
the mean and log-std heads fused into one last layer; the twin critics stacked, weights
[2, in, out] and biases [2, 1, out] per layer).

It also records SB3's log-density of squashed draws from unsaturated to fully saturated (|u| up
to 12), where bex's `(1 + 1e-6) - a^2` and SB3's `1 - a^2 + 1e-6` part.

Run through scripts/record-sb3-fixture.sh, which makes the pinned venv and the noise.
"""

import sys

import gymnasium as gym
import numpy as np
import stable_baselines3
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution

TASK = "Hopper-v4"
SEED = 0
HIDDEN = [32, 32]
COLLECT = 3000
UPDATES = 10
BATCH = 256
INDEX_SEED = 12345


def flat(tensors):
    return np.concatenate([t.detach().cpu().numpy().astype(np.float32).ravel() for t in tensors])


def actor_tensors(model, of=lambda p: p):
    """The actor's parameters (or `of` each, e.g. its Adam moment) in bex's flat layout."""
    actor = model.actor
    linears = [m for m in actor.latent_pi if isinstance(m, torch.nn.Linear)]
    out = []
    for linear in linears:
        out += [of(linear.weight), of(linear.bias)]
    out.append(torch.cat([of(actor.mu.weight), of(actor.log_std.weight)], 0))
    out.append(torch.cat([of(actor.mu.bias), of(actor.log_std.bias)], 0))
    return flat(out)


def critic_tensors(critic, of=lambda p: p):
    """Both critics' parameters (or `of` each) stacked as bex's StackedMlp lays them out."""
    nets = [[m for m in q if isinstance(m, torch.nn.Linear)] for q in critic.q_networks]
    out = []
    for layer in range(len(nets[0])):
        out.append(torch.stack([of(net[layer].weight).t() for net in nets]))
        out.append(torch.stack([of(net[layer].bias).unsqueeze(0) for net in nets]))
    return flat(out)


def adam_moment(optimizer, name):
    state = optimizer.state
    return lambda p: state[p][name] if p in state else torch.zeros_like(p)


def snapshot(model, record, k):
    record[f"actor_{k}"] = actor_tensors(model)
    record[f"critic_{k}"] = critic_tensors(model.critic)
    record[f"critic_target_{k}"] = critic_tensors(model.critic_target)
    record[f"log_alpha_{k}"] = model.log_ent_coef.detach().numpy().astype(np.float32).ravel()
    for net, optimizer in (("actor", model.actor.optimizer), ("critic", model.critic.optimizer)):
        for moment, name in (("m", "exp_avg"), ("v", "exp_avg_sq")):
            of = adam_moment(optimizer, name)
            tensors = actor_tensors(model, of) if net == "actor" else critic_tensors(model.critic, of)
            record[f"{net}_adam_{moment}_{k}"] = tensors
    alpha_state = model.ent_coef_optimizer.state.get(model.log_ent_coef, {})
    for moment, name in (("m", "exp_avg"), ("v", "exp_avg_sq")):
        value = alpha_state.get(name, torch.zeros(1))
        record[f"log_alpha_adam_{moment}_{k}"] = value.detach().numpy().astype(np.float32).ravel()


def main():
    if len(sys.argv) != 3:
        sys.exit("usage: record_sb3_fixture.py NOISE OUT.npz")
    noise_path, out = sys.argv[1:]
    torch.set_num_threads(1)
    env = gym.make(TASK)
    action_dim = env.action_space.shape[0]
    noise = np.fromfile(noise_path, dtype="<f4")
    if noise.size != UPDATES * 2 * BATCH * action_dim:
        sys.exit(f"record_sb3_fixture: {noise_path} holds {noise.size} values, expected "
                 f"{UPDATES} x 2 x {BATCH} x {action_dim}")
    noise = noise.reshape(UPDATES * 2, BATCH, action_dim)

    # learning_starts = COLLECT: learn() collects COLLECT warm-up transitions and trains on none
    # (SB3 trains only once num_timesteps > learning_starts).
    model = SAC("MlpPolicy", env, seed=SEED, learning_starts=COLLECT, batch_size=BATCH,
                policy_kwargs=dict(net_arch=HIDDEN), device="cpu", verbose=0)
    record = {}
    snapshot(model, record, 0)
    model.learn(total_timesteps=COLLECT)
    buffer = model.replay_buffer
    assert buffer.pos == COLLECT and not buffer.full, "the warm-up filled the buffer unexpectedly"
    init = {key: record[key] for key in record}
    snapshot(model, record, 0)
    assert all(np.array_equal(init[key], record[key]) for key in init), "learn() trained"

    record["obs"] = buffer.observations[:COLLECT, 0].astype(np.float32)
    record["actions"] = buffer.actions[:COLLECT, 0].astype(np.float32)
    record["rewards"] = buffer.rewards[:COLLECT, 0].astype(np.float32)
    record["next_obs"] = buffer.next_observations[:COLLECT, 0].astype(np.float32)
    record["terminated"] = (buffer.dones[:COLLECT, 0] * (1 - buffer.timeouts[:COLLECT, 0])).astype(np.float32)
    assert record["terminated"].sum() >= 10, "too few terminal transitions in the warm-up"

    indices = np.random.default_rng(INDEX_SEED).integers(0, COLLECT, size=(UPDATES, BATCH))
    record["indices"] = indices.astype(np.int64)
    record["noise"] = noise.astype(np.float32)

    batches = iter(indices)
    buffer.sample = lambda batch_size, env=None: buffer._get_samples(next(batches), env=env)
    draws = iter(noise)

    def rsample(self, sample_shape=torch.Size()):
        eps = torch.as_tensor(next(draws))
        assert eps.shape == self.loc.shape, f"noise {tuple(eps.shape)} for a draw of {tuple(self.loc.shape)}"
        return self.loc + eps * self.scale

    torch.distributions.Normal.rsample = rsample
    losses = []
    for k in range(1, UPDATES + 1):
        model.train(gradient_steps=1, batch_size=BATCH)
        logged = model.logger.name_to_value
        losses.append([logged["train/critic_loss"], logged["train/actor_loss"],
                       logged["train/ent_coef"], logged["train/ent_coef_loss"]])
        snapshot(model, record, k)
    assert next(draws, None) is None and next(batches, None) is None, "SB3 drew fewer batches or draws than recorded"
    # critic, actor, alpha (the one the update used), alpha loss: one row per update.
    record["losses"] = np.asarray(losses, dtype=np.float64)

    # Squashed draws from unsaturated to saturated: u = mu + sigma eps with |u| up to 12.
    u = np.linspace(-12.0, 12.0, 97, dtype=np.float32)
    mu = u.reshape(-1, 1).repeat(action_dim, 1)
    mu[:, 1:] = 0.0  # one saturating dimension, the others near the origin
    log_std = np.full_like(mu, -1.0)
    eps = np.tile(np.asarray([0.0, 0.5, -0.5], dtype=np.float32)[:action_dim], (len(u), 1))
    draws = iter([eps])
    dist = SquashedDiagGaussianDistribution(action_dim)
    actions, log_prob = dist.log_prob_from_params(torch.as_tensor(mu), torch.as_tensor(log_std))
    record["squash_mu"], record["squash_log_std"], record["squash_eps"] = mu, log_std, eps
    record["squash_action"] = actions.numpy()
    record["squash_log_prob"] = log_prob.numpy().astype(np.float32)

    record["meta"] = np.asarray([SEED, COLLECT, UPDATES, BATCH, *HIDDEN], dtype=np.int64)
    np.savez_compressed(out, **record)
    print(f"record_sb3_fixture: {out}: SB3 {stable_baselines3.__version__}, torch {torch.__version__}, "
          f"{TASK}, {COLLECT} transitions ({int(record['terminated'].sum())} terminal), {UPDATES} updates")


if __name__ == "__main__":
    main()
