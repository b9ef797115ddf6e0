"""Time the pieces of one closed-loop step (world, Phi, law, adaptation) and the whole step, each as a lax.scan
over time vmapped over seeds, on the bench's DNN-Phi problem (`experiments.bench_rollout.Problem`).

    python -m experiments.profile_rollout [--batch 1024] [--steps 200]

Prints one JSON line per piece: seconds per closed-loop step per seed (best of 3 after compiling).
"""
from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp

from experiments.bench_rollout import DT, Problem
from magic_jax.adaptation import adaptation_step
from magic_jax.basis import control_matrix_correction, regressor
from magic_jax.control import control, init_controller


def timed(f, *args, repeats=3):
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    return best, compile_s


def pieces(problem: Problem, batch: int, steps: int):
    world, wp, cp = problem.world, problem.wp, problem.cp
    keys = problem.keys(batch)
    ws0 = jax.vmap(lambda k: world.reset(wp, k))(keys)
    cs0 = jax.vmap(lambda k: init_controller(cp))(keys)
    ref = jax.vmap(problem.make_reference)(keys)
    obs0 = jax.vmap(lambda ws: world.observe(wp, ws))(ws0)
    u0 = jnp.full((batch, 2), 0.3)

    def scan(body, carry):
        return jax.jit(lambda c: jax.lax.scan(lambda c, k: (body(c, k), None), c, jnp.arange(steps))[0])

    def world_body(ws, k):
        obs = jax.vmap(lambda s: world.observe(wp, s))(ws)
        return jax.vmap(lambda s, u: world.step(wp, s, u))(ws, u0 + 0.0 * obs.v)

    def phi_body(x, k):
        phi = jax.vmap(cp.basis)(x, obs0.features)
        return x + 1e-6 * phi.sum((-1, -2))

    def law_body(x, k):
        phi = jax.vmap(cp.basis)(obs0.x, obs0.features)
        def one(x, phi, v, vd):
            o = obs0.replace(v=x, x=x)
            B_hat = cp.law.B + control_matrix_correction(phi, cp.theta0)
            r = type("R", (), {"v": v, "v_dot": vd})()
            u, s, _ = cp.law.control(o, r, B_hat)
            return regressor(phi, u).sum(-1) * 1e-6 + x
        o = obs0
        return jax.vmap(lambda x, phi, v, vd: one_obs(x, phi, v, vd))(x, phi, ref.v[:, k], ref.v_dot[:, k])

    def one_obs(x, phi, v, vd):
        from magic_jax.interfaces import Obs
        o = Obs(pose=jnp.zeros(3), v=x, x=x, features=jnp.zeros(1), terrain=jnp.zeros((), jnp.int32))
        B_hat = cp.law.B + control_matrix_correction(phi, cp.theta0)
        r = type("R", (), {"v": v, "v_dot": vd})()
        u, s, _ = cp.law.control(o, r, B_hat)
        return regressor(phi, u).sum(-1) * 1e-6 + x

    H = jnp.ones((batch, 2, 4)) * 0.1
    y = jnp.ones((batch, 2)) * 0.01

    def adapt_body(st, k):
        return jax.vmap(lambda st, H, y: adaptation_step(st, H, y, H, y, cp.dt, cp.adaptation, cp.config,
                                                         cp.theta_prior))(st, H, y)

    def full_body(carry, k):
        ws, cs = carry

        def one(ws, cs, v, vd):
            obs = world.observe(wp, ws)
            r = type("R", (), {"v": v, "v_dot": vd})()
            u, cs, _ = control(cp, cs, obs, r)
            return world.step(wp, ws, u), cs

        return jax.vmap(one)(ws, cs, ref.v[:, k], ref.v_dot[:, k])

    out = {}
    for name, body, c in (("world", world_body, ws0), ("phi", phi_body, obs0.x),
                          ("law", lambda x, k: jax.vmap(one_obs)(x, jax.vmap(cp.basis)(obs0.x, obs0.features) * 0 + phi_c, ref.v[:, k], ref.v_dot[:, k]), obs0.x),
                          ("adaptation", adapt_body, cs0.adaptation), ("full_step", full_body, (ws0, cs0))):
        if name == "law":
            phi_c = jax.vmap(cp.basis)(obs0.x, obs0.features)
            body = lambda x, k, phi_c=phi_c: jax.vmap(one_obs)(x, phi_c, ref.v[:, k], ref.v_dot[:, k])
        best, comp = timed(scan(body, c), c)
        out[name] = {"us_per_seed_step": 1e6 * best / (batch * steps), "compile_s": comp}
    return out


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--phi", default="dnn")
    a = p.parse_args(argv)
    res = pieces(Problem(a.phi, a.steps), a.batch, a.steps)
    for k, v in res.items():
        print(json.dumps({"piece": k, "phi": a.phi, "batch": a.batch, **v, "load_avg_1m": os.getloadavg()[0]}))


if __name__ == "__main__":
    main()
