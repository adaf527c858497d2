"""Data-parallel PPO: the env axis sharded over 4 (virtual CPU) devices gives the single-device update."""
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

CHECK = r"""
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh
from lite_jax.optim import adamw
from lite_jax.policies import make_policy
from lite_jax.ppo import PPOConfig, init_train_state, make_update, shard_train_state
from tests.helpers import GoalBandit

assert jax.device_count() == 4, jax.devices()
mesh = Mesh(np.array(jax.devices()), ("data",))
env = GoalBandit()
opt = adamw(1e-3, max_grad_norm=1.0)

cfg = PPOConfig(num_envs=8, num_steps=4, epochs=2, minibatches=2, ent_coef=0.01)
policy = make_policy("ans_global", jax.random.PRNGKey(0), 16, hidden=64)
ts = init_train_state(env, policy, opt, None, cfg, jax.random.PRNGKey(1))
one = jax.jit(make_update(env, opt, cfg))
four = jax.jit(make_update(env, opt, cfg, mesh))
a, b = ts, shard_train_state(ts, mesh)
for _ in range(2):
    a, ma = one(a, None)
    b, mb = four(b, None)
assert b.env_state.target.sharding.spec[0] == "data"
for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    x, y = np.asarray(x), np.asarray(y)
    assert x.shape == y.shape
    err = np.max(np.abs(x.astype(float) - y.astype(float)), initial=0.0)
    assert err <= 1e-4 * (1 + np.max(np.abs(x), initial=0.0)), err
for k in ma:
    assert np.allclose(float(ma[k]), float(mb[k]), rtol=1e-3, atol=1e-5, equal_nan=True), (k, ma[k], mb[k])
moved = max(float(jnp.abs(p - q).max()) for p, q in zip(jax.tree.leaves(policy), jax.tree.leaves(b.policy)))
assert moved > 1e-4, moved   # the update did change the parameters

print("ok")
"""

# imitation of an expert that labels some decisions only, unevenly over the devices: the loss is
# normalised by the labelled decisions of all of them (a local count weights devices unequally)
IMITATE = r"""
from lite_jax import explorers

def bandit_expert(world):
    def target(maps):
        r, c = jnp.unravel_index(jnp.argmax(maps[1]), maps[1].shape)
        return jnp.stack([c, r]).astype(jnp.float32) + 0.5, c < 6
    return target

explorers.EXPERTS["bandit"] = bandit_expert
cfg = PPOConfig(num_envs=8, num_steps=4, epochs=1, minibatches=2, imitate="bandit", imitate_frames=10 ** 6)
policy = make_policy("lite2d", jax.random.PRNGKey(0), 16, channels=(8, 8, 8, 8), d=16, depth=1, heads=2)
ts = init_train_state(env, policy, opt, None, cfg, jax.random.PRNGKey(2))
a, ma = jax.jit(make_update(env, opt, cfg))(ts, None)
b, mb = jax.jit(make_update(env, opt, cfg, mesh))(shard_train_state(ts, mesh), None)
assert 0.1 < float(ma["expert_found"]) < 0.9, ma["expert_found"]
for x, y in zip(jax.tree.leaves(a.policy), jax.tree.leaves(b.policy)):
    x, y = np.asarray(x), np.asarray(y)
    err = np.max(np.abs(x.astype(float) - y.astype(float)), initial=0.0)
    assert err <= 1e-4 * (1 + np.max(np.abs(x), initial=0.0)), err
assert np.allclose(float(ma["imitation_nll"]), float(mb["imitation_nll"]), rtol=1e-3), (ma, mb)
print("ok")
"""


def on_four_devices(code):
    """Run ``code`` in a fresh interpreter with 4 virtual CPU devices; each of its checks prints "ok" at its end."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True,
                       text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    done = [line for line in r.stdout.splitlines() if line.startswith("ok")]
    assert len(done) == code.count('print("ok"'), r.stdout               # every check ran to its end


EVAL = r"""
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh
import eval as ev
from envs.world import EnvParams, World, WorldConfig
from envs import floor as fl
from lite_jax.explorers import random_goals
from tests.helpers import box_floor

mesh = Mesh(np.array(jax.devices()), ("data",))
world = World(WorldConfig(L=48, M=96, episode_frames=100, n_rays=32))
params = EnvParams.from_floors(fl.stack_floors([box_floor(s) for s in range(4)]))
one = ev.compile_episodes(world, params, random_goals(48), 0)(jax.random.PRNGKey(0), params)[0]
four = ev.compile_episodes(world, params, random_goals(48), 0, mesh)(jax.random.PRNGKey(0), params)[0]
cr = four["coverage_ratio"]
assert not cr.sharding.is_fully_replicated, cr.sharding   # the episode batch was split
for k in one:
    assert np.allclose(np.asarray(one[k]), np.asarray(four[k]), atol=1e-5), k
print("ok", np.asarray(cr[-1]))
"""


def test_sharded_update_and_evaluation_equal_single_device():
    """Equal updates over two iterations (optimiser state included): the single-device learner's
    tests (test_ppo) then hold for the sharded one; and equal evaluation episodes. One interpreter
    for both (each start imports jax and the project again)."""
    on_four_devices(CHECK + IMITATE + EVAL)
