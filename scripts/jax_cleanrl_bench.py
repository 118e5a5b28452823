"""Update throughput of CleanRL-style JAX TD3 and SAC at the gyroscope's sizes (issue 18).

The anchors for `gyro-server bench learner --algo td3|sac`: the update of CleanRL's
`td3_continuous_action_jax.py` (twin critics, target policy smoothing, the actor and the targets
every 2nd update) and a SAC update written the same way (twin critics, tanh-Gaussian actor with
log σ in [−5, 2], α tuned to −dim A, the actor, α and the targets every update, as our SAC does).
Each update is ONE jitted function (XLA fuses everything it can: JAX's best case), timed on random
batches after warm-up with block_until_ready per update. 9-D observations, 2-D actions in [−1, 1],
batch 256, Adam 3e-4, γ = 0.99, τ = 0.005: the defaults of both sides.

Usage: python scripts/jax_cleanrl_bench.py --algo td3|sac --hidden 64x2 [--seconds 5] [--json]
(run by scripts/bench_jax_reference.sh's venv: jax, flax, optax).
"""

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import flax.linen as nn
import optax

OBS, ACT, BATCH = 9, 2, 256


class Mlp(nn.Module):
    widths: tuple
    out: int

    @nn.compact
    def __call__(self, x):
        for w in self.widths:
            x = nn.relu(nn.Dense(w)(x))
        return nn.Dense(self.out)(x)


def networks(widths, actor_out, key):
    """An actor with `actor_out` outputs, twin critics on [s; a] (vmapped), their parameters."""
    actor, critic = Mlp(widths, actor_out), Mlp(widths, 1)
    k1, k2, k3 = jax.random.split(key, 3)
    obs0, act0 = jnp.zeros((1, OBS)), jnp.zeros((1, ACT))
    pa = actor.init(k1, obs0)
    pq = jax.vmap(lambda k: critic.init(k, jnp.concatenate([obs0, act0], -1)))(
        jax.random.split(k2, 2))
    return actor, critic, pa, pq, k3


def td3(widths, key):
    actor, critic, pa, pq, k3 = networks(widths, ACT, key)
    opt = optax.adam(3e-4)
    state = dict(pa=pa, pq=pq, ta=pa, tq=pq, oa=opt.init(pa), oq=opt.init(pq), key=k3)
    pi = lambda p, o: jnp.tanh(actor.apply(p, o))
    q = lambda p, o, a: jax.vmap(lambda pp: critic.apply(pp, jnp.concatenate([o, a], -1)))(p)

    def update(state, batch, with_actor):
        o, a, r, o2, d = batch
        key, k = jax.random.split(state["key"])
        noise = jnp.clip(jax.random.normal(k, a.shape) * 0.2, -0.5, 0.5)
        a2 = jnp.clip(pi(state["ta"], o2) + noise, -1.0, 1.0)
        y = r + 0.99 * (1.0 - d) * jnp.min(q(state["tq"], o2, a2), 0)[..., 0]
        y = jax.lax.stop_gradient(y)
        lq = lambda p: ((q(p, o, a)[..., 0] - y) ** 2).mean(1).sum()
        gq = jax.grad(lq)(state["pq"])
        uq, oq = opt.update(gq, state["oq"])
        state = dict(state, pq=optax.apply_updates(state["pq"], uq), oq=oq, key=key)
        if with_actor:
            la = lambda p: -q(state["pq"], o, pi(p, o))[0].mean()
            ga = jax.grad(la)(state["pa"])
            ua, oa = opt.update(ga, state["oa"])
            pa = optax.apply_updates(state["pa"], ua)
            soft = lambda t, s: optax.incremental_update(s, t, 0.005)
            state = dict(state, pa=pa, oa=oa, ta=soft(state["ta"], pa),
                         tq=soft(state["tq"], state["pq"]))
        return state

    fast, full = jax.jit(lambda s, b: update(s, b, False)), jax.jit(lambda s, b: update(s, b, True))
    return state, lambda s, b, i: (full if i % 2 == 0 else fast)(s, b)


def sac(widths, key):
    actor, critic, pa, pq, k3 = networks(widths, 2 * ACT, key)
    opt = optax.adam(3e-4)
    log_alpha = jnp.zeros(())
    state = dict(pa=pa, pq=pq, tq=pq, la=log_alpha, oa=opt.init(pa), oq=opt.init(pq),
                 ol=opt.init(log_alpha), key=k3)
    q = lambda p, o, a: jax.vmap(lambda pp: critic.apply(pp, jnp.concatenate([o, a], -1)))(p)

    def sample(p, o, k):
        mean, log_std = jnp.split(actor.apply(p, o), 2, -1)
        log_std = -5.0 + 0.5 * (2.0 - -5.0) * (jnp.tanh(log_std) + 1.0)
        std = jnp.exp(log_std)
        u = mean + std * jax.random.normal(k, mean.shape)
        a = jnp.tanh(u)
        logp = (-0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi)).sum(-1)
        logp -= jnp.log(1.0 - a ** 2 + 1e-6).sum(-1)
        return a, logp

    def update(state, batch):
        o, a, r, o2, d = batch
        key, k1, k2 = jax.random.split(state["key"], 3)
        alpha = jnp.exp(state["la"])
        a2, logp2 = sample(state["pa"], o2, k1)
        v2 = jnp.min(q(state["tq"], o2, a2), 0)[..., 0] - alpha * logp2
        y = jax.lax.stop_gradient(r + 0.99 * (1.0 - d) * v2)
        lq = lambda p: ((q(p, o, a)[..., 0] - y) ** 2).mean(1).sum()
        gq = jax.grad(lq)(state["pq"])
        uq, oq = opt.update(gq, state["oq"])
        pq = optax.apply_updates(state["pq"], uq)

        def la(p):
            an, logp = sample(p, o, k2)
            return (alpha * logp - jnp.min(q(pq, o, an), 0)[..., 0]).mean(), logp

        (_, logp), ga = jax.value_and_grad(la, has_aux=True)(state["pa"])
        ua, oa = opt.update(ga, state["oa"])
        logp = jax.lax.stop_gradient(logp)
        gl = jax.grad(lambda l: (-jnp.exp(l) * (logp - ACT)).mean())(state["la"])
        ul, ol = opt.update(gl, state["ol"])
        return dict(pa=optax.apply_updates(state["pa"], ua), pq=pq,
                    tq=optax.incremental_update(pq, state["tq"], 0.005),
                    la=optax.apply_updates(state["la"], ul), oa=oa, oq=oq, ol=ol, key=key)

    step = jax.jit(update)
    return state, lambda s, b, i: step(s, b)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--algo", choices=["td3", "sac"], required=True)
    ap.add_argument("--hidden", default="64x2")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    width, depth = (int(v) for v in args.hidden.split("x"))
    key = jax.random.PRNGKey(0)
    state, update = {"td3": td3, "sac": sac}[args.algo]((width,) * depth, key)
    kb = jax.random.split(jax.random.PRNGKey(1), 5)
    batch = (jax.random.uniform(kb[0], (BATCH, OBS), minval=-1, maxval=1),
             jax.random.uniform(kb[1], (BATCH, ACT), minval=-1, maxval=1),
             jax.random.uniform(kb[2], (BATCH,), minval=-1, maxval=0),
             jax.random.uniform(kb[3], (BATCH, OBS), minval=-1, maxval=1),
             (jax.random.uniform(kb[4], (BATCH,)) < 0.01).astype(jnp.float32))
    for i in range(20):
        state = update(state, batch, i)
    jax.block_until_ready(state)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < args.seconds:
        state = update(state, batch, n)
        jax.block_until_ready(state)
        n += 1
    rate = n / (time.perf_counter() - t0)
    out = dict(impl="jax-cleanrl", algo=args.algo, hidden=args.hidden, batch=BATCH,
               updates_per_s=rate, jax=jax.__version__, cpus=os.cpu_count())
    print(json.dumps(out) if args.json else f"{args.algo} {args.hidden}: {rate:.1f} updates/s")


if __name__ == "__main__":
    main()
