#!/usr/bin/env python3
"""A vectorized numpy implementation of one round of marl-core's NetworkedSim::step.

The baseline of `bench/core.py`: the same per-round math as marl-core (docs/ALGORITHM.md),
written the way a numpy user would write it: arrays over agents, float64, buffers allocated
once, no Python loop over agents. One round:

  plant      r = sign*(k0 + ka*a^2 + ks*s^2) + (u - 0.5),  s' = phi|s| + B.a + sqrt(1-phi^2) xi
  critic     phi(s, a, means) for the preset (paper K = 5, compat K = 5N + 9)
  TD (9)(6)(7), actor (10) (epg / spg / natural) for the transition completed this round
  consensus  (8) over the round's random graph, uniform or metropolis weights
  act        a' = theta_i . psi_i(s') + sigma z
  statistics mean reward, disagreement (RMS, max), each agent's distance to its
             neighbourhood mean before mixing (NetworkedSim's MixReport)

Modes:
  verify TRACE   replays a trace written by `netmarl bench-core --export-trace` (marl-core's
                 own random draws and results) and fails unless every round's results match
                 marl-core's within the tolerance
  time           steps/s for simulator steps and for the replicate workload, with numpy's
                 own generator (the same distributions, drawn in blocks)
"""

import argparse
import json
import math
import os
import sys
import time

# One BLAS thread unless the caller chose otherwise: the Rust side runs on one core, and on
# this 2-core machine a second BLAS thread made the consensus product up to 6x slower
# whenever anything else was running.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

POLICY_FEATURES = 5
COMPAT_STATE_FEATURES = 9
PAPER_K = 5
RBF_DENOMINATOR = 2.0 * 0.1
DIVERGENCE_LIMIT = 1e12
# Rows of random draws generated per call in timing mode.
DRAW_BLOCK = 512

# Keep in step with REPLICATE_DEFINITION in src/bench_core.rs.
REPLICATE_DEFINITION = (
    "the networked learning jobs of `netmarl replicate`'s spec (ExperimentSpec::paper with "
    "replicate's defaults: N = 20, metropolis weights, random graph, cost reward, t0 = 1000) "
    "for one seed: critic paper x actor {epg, spg} and critic compat x actor {epg, spg, "
    "natural}, 5 jobs; each job builds its model and simulator and runs S learning steps "
    "(S + 1 rounds of NetworkedSim::step); no centralized jobs, no baselines, no J(theta) "
    "evaluation, no files"
)
REPLICATE_JOBS = [
    ("paper", "epg"),
    ("paper", "spg"),
    ("compat", "epg"),
    ("compat", "spg"),
    ("compat", "natural"),
]


class Diverged(Exception):
    """The critic or a TD error left the sane range (marl-core's DIVERGENCE_LIMIT)."""


class Config:
    """The fields of marl-core's RunConfig the math reads."""

    def __init__(self, n, critic="compat", actor="epg", weights="uniform", phi=0.9,
                 sigma=0.1, reward="cost", t0=1000.0, critic_exponent=0.65,
                 actor_exponent=0.85, theta_max=10.0, topology="random", step_rule="scaled"):
        if not 2 <= n <= 1000:
            raise ValueError(f"n = {n} is out of range: 2 <= n <= 1000")
        if critic not in ("paper", "compat"):
            raise ValueError(f"unknown critic {critic!r}")
        if actor not in ("epg", "spg", "natural") or (actor == "natural" and critic != "compat"):
            raise ValueError(f"actor {actor!r} with critic {critic!r}")
        if weights not in ("uniform", "metropolis"):
            raise ValueError(f"unknown weights {weights!r}")
        if reward not in ("cost", "paper-literal"):
            raise ValueError(f"unknown reward {reward!r}")
        if topology != "random":
            raise ValueError("only the paper's random graph is implemented")
        if step_rule not in ("scaled", "paper"):
            raise ValueError(f"unknown step rule {step_rule!r}")
        self.n, self.critic, self.actor, self.weights = n, critic, actor, weights
        self.phi, self.sigma, self.reward, self.t0 = phi, sigma, reward, t0
        self.critic_exponent, self.actor_exponent = critic_exponent, actor_exponent
        self.theta_max = theta_max
        # marl-core's StepRule: `scaled`, with kappa = max(1, N/20), shifts the critic's
        # offset to t0 * kappa^(1/x) and divides the actor's schedule by kappa.
        kappa = max(1.0, n / 20.0) if step_rule == "scaled" else 1.0
        self.critic_t0 = t0 * kappa ** (1.0 / critic_exponent)
        self.actor_factor = 1.0 / kappa
        self.k = PAPER_K if critic == "paper" else POLICY_FEATURES * n + COMPAT_STATE_FEATURES

    @classmethod
    def from_trace(cls, c):
        return cls(n=c["n"], critic=c["critic"], actor=c["actor"], weights=c["weights"],
                   phi=c["phi"], sigma=c["sigma"], reward=c["reward"], t0=c["t0"],
                   critic_exponent=c["critic_exponent"], actor_exponent=c["actor_exponent"],
                   theta_max=c["theta_max"], topology=c["topology"],
                   step_rule=c.get("step_rule", "paper"))


class Env:
    """B, reward coefficients and feature centres of one environment."""

    def __init__(self, b, k, policy_centres, e_centres, f_centres):
        self.b = np.ascontiguousarray(b, dtype=np.float64)
        k = np.asarray(k, dtype=np.float64)
        self.k0, self.ka, self.ks = (np.ascontiguousarray(k[:, j]) for j in range(3))
        self.policy_centres = np.ascontiguousarray(policy_centres, dtype=np.float64)
        self.e_centres = np.ascontiguousarray(e_centres, dtype=np.float64)
        self.f_centres = np.ascontiguousarray(f_centres, dtype=np.float64)

    @classmethod
    def from_trace(cls, e):
        n = e["n"]
        return cls(e["b"], e["k"], e["policy_centres"],
                   np.asarray(e["e_centres"]).reshape(n, n),
                   np.asarray(e["f_centres"]).reshape(n, PAPER_K - 2))

    @classmethod
    def draw(cls, n, rng):
        """The same distributions as marl-core's Environment::draw, from numpy's generator."""
        b = rng.random(n)
        k = rng.random((n, 3))
        pc = rng.random((n, POLICY_FEATURES))
        upper = np.triu(rng.random((n, n)))
        e = upper + np.triu(upper, 1).T
        f = rng.random((n, PAPER_K - 2))
        return cls(b, k, pc, e, f)


def rbf_into(s, centres, scratch, out):
    """out = exp(-(s - c)^2 / (2 * 0.1)) for every centre c, without temporaries."""
    np.subtract(s, centres, out=scratch)
    np.multiply(scratch, scratch, out=scratch)
    np.divide(scratch, -RBF_DENOMINATOR, out=scratch)
    np.exp(scratch, out=out)
    return out


class NetSim:
    """N networked agents and the plant, fault-free, state as arrays over agents."""

    def __init__(self, cfg, env, s0, z0):
        n, k = cfg.n, cfg.k
        self.cfg, self.env, self.n, self.k = cfg, env, n, k
        # sign * (k0 + ka a^2 + ks s^2) with the sign folded into the coefficients:
        # negation is exact, so this is the same number.
        sign = -1.0 if cfg.reward == "cost" else 1.0
        self.k0, self.ka, self.ks = sign * env.k0, sign * env.ka, sign * env.ks
        self.noise = math.sqrt(1.0 - cfg.phi * cfg.phi)
        self.paper = cfg.critic == "paper"
        self.agents = np.arange(n)
        self.theta = np.zeros((n, POLICY_FEATURES))
        self.w = np.zeros((n, k))
        self.mu = np.zeros(n)
        self.t = 0
        self.round = 0
        # Buffers: critic points and policy features alternate between "now" and "prev".
        self.points = np.zeros((2, k))
        # Every RBF of a state in one array (one exp call per round): the policy features,
        # then compat's rho or paper's E and F. Two of them, for s_t and s_{t+1}.
        pieces = [env.policy_centres.ravel()]
        if cfg.critic == "paper":
            pieces += [env.e_centres.ravel(), env.f_centres.ravel()]
        else:
            pieces.append(-1.0 + 0.5 * np.arange(COMPAT_STATE_FEATURES))
        self.centres = np.concatenate(pieces)
        self.feats = np.zeros((2, self.centres.size))
        self.scratch_feats = np.empty(self.centres.size)
        p = POLICY_FEATURES * n
        self.psis = [f[:p].reshape(n, POLICY_FEATURES) for f in self.feats]
        self.wt = np.empty((n, k))
        self.w_next = np.empty((n, k))
        self.scratch_w = np.empty((n, k))
        self.mix_matrix = np.zeros((2 * n if cfg.weights == "metropolis" else n, n))
        self.mix_out = np.empty((2 * n, k))
        self.cur = 0
        if self.paper:
            self.e_now = [f[p:p + n * n].reshape(n, n) for f in self.feats]
            self.f_now = [f[p + n * n:].reshape(n, PAPER_K - 2) for f in self.feats]
            self.ea = [None, None]
            self.points[:, PAPER_K - 1] = 1.0
        else:
            self.rhos = [f[p:] for f in self.feats]
            # Flat indices of agent i's block w_i[5i .. 5i+5] in the (n, k) critic matrix.
            self.blocks = (self.agents[:, None] * (k + POLICY_FEATURES)
                           + np.arange(POLICY_FEATURES)[None, :])
        self.has_prev = False
        self.a_prev = self.r_prev = None
        self.mix_disagreement = None
        # Round 0: every agent acts in s0 (theta = 0, so eta = 0).
        self.s = float(s0)
        rbf_into(self.s, self.centres, self.scratch_feats, self.feats[0])
        psi = self.psis[0]
        self.m = np.einsum("ij,ij->i", self.theta, psi)
        self.a = self.m + cfg.sigma * np.asarray(z0)

    def _point(self, s, a, m, psi):
        """phi(s, a, means) into points[cur] (plus what the EPG gradient needs)."""
        cur, n = self.cur, self.n
        phi = self.points[cur]
        if self.paper:
            e = self.e_now[cur]
            ea = e @ a
            self.ea[cur] = ea
            phi[0] = a @ ea
            phi[1:PAPER_K - 1] = a @ self.f_now[cur]
        else:
            scale = (a - m) / self.cfg.sigma
            np.multiply(scale[:, None], psi, out=phi[:POLICY_FEATURES * n].reshape(n, POLICY_FEATURES))
            phi[POLICY_FEATURES * n:] = self.rhos[cur]
        return phi

    def _mix(self, wt, ea, eb):
        """Consensus (8) over the graph with edges ea[k]--eb[k]; returns the new critics.

        The round's weight matrix is built dense and applied with one BLAS product: at
        these sizes that beats every sparse numpy formulation tried (np.add.reduceat,
        np.add.at, padded neighbour slots, cumulative sums)."""
        n = self.n
        count = np.bincount(ea, minlength=n)
        count += np.bincount(eb, minlength=n)
        count += 1  # |N_i| + 1
        agents = self.agents
        mat = self.mix_matrix
        mat.fill(0.0)
        if self.cfg.weights == "uniform":
            # Row i: 1/(1 + d_i) on N_i and i. Uniform weights *are* the neighbourhood mean.
            c = 1.0 / count
            mat[ea, eb] = c[ea]
            mat[eb, ea] = c[eb]
            mat[agents, agents] = c
            out = np.matmul(mat[:n], wt, out=self.w_next)
            mean = out
        else:
            # Off the diagonal 1/(1 + max(d_i, d_j)), on it 1 - the row's sum; rows n..2n
            # hold the neighbourhood mean (MixReport's disagreement).
            c = 1.0 / np.maximum(count[ea], count[eb])
            mat[ea, eb] = c
            mat[eb, ea] = c
            mat[agents, agents] = 0.0
            mat[agents, agents] = 1.0 - mat[:n].sum(axis=1)
            inv = 1.0 / count
            mat[n + ea, eb] = inv[ea]
            mat[n + eb, ea] = inv[eb]
            mat[n + agents, agents] = inv
            both = np.matmul(mat, wt, out=self.mix_out)
            out = both[:n]
            mean = both[n:]
        dev = np.subtract(wt, mean, out=self.scratch_w)
        self.mix_disagreement = np.sqrt(np.einsum("ij,ij->i", dev, dev))
        return out

    def step(self, z, u, xi, ea, eb):
        """One round with this round's draws: exploration normals z (for the next actions),
        reward uniforms u, state noise xi, and the round's graph. Returns the round's
        (s, mean reward, disagreement, disagreement max)."""
        cfg, env, n = self.cfg, self.env, self.n
        s, a, m = self.s, self.a, self.m
        cur = self.cur
        psi = self.psis[cur]
        # Plant.
        r = self.k0 + self.ka * a * a + self.ks * s * s
        r += u
        r -= 0.5
        s_next = cfg.phi * abs(s) + float(env.b @ a) + self.noise * xi
        phi_now = self._point(s, a, m, psi)
        self.mix_disagreement = None
        w = self.w
        if self.has_prev:
            prev = 1 - cur
            phi_prev, psi_prev, a_prev = self.points[prev], self.psis[prev], self.a_prev
            base = self.t + cfg.t0
            beta_w = (self.t + cfg.critic_t0) ** -cfg.critic_exponent
            beta_theta = cfg.actor_factor * base ** -cfg.actor_exponent
            q = w @ self.points.T  # (n, 2): Q at both points for every agent's w
            delta = self.r_prev - self.mu + q[:, cur] - q[:, prev]
            mu = (1.0 - beta_w) * self.mu + beta_w * self.r_prev
            wt = self.wt
            np.multiply((beta_w * delta)[:, None], phi_prev, out=wt)
            wt += w
            if (not np.abs(delta).max() <= DIVERGENCE_LIMIT
                    or not np.abs(wt).max() <= DIVERGENCE_LIMIT):
                raise Diverged(self.t)
            theta = self.theta
            eta = np.einsum("ij,ij->i", theta, psi_prev)
            if cfg.actor == "natural":
                theta += beta_theta * w.take(self.blocks)
            else:
                if cfg.actor == "spg":
                    g = delta * (a_prev - eta) / (cfg.sigma * cfg.sigma)
                elif self.paper:
                    e_prev = self.e_now[prev]
                    e_tilde = self.ea[prev] + e_prev.diagonal() * (eta - a_prev)
                    lin = np.einsum("ij,ij->i", self.f_now[prev], w[:, 1:PAPER_K - 1])
                    g = 2.0 * w[:, 0] * e_tilde + lin
                else:
                    g = np.einsum("ij,ij->i", psi_prev, w.take(self.blocks)) / cfg.sigma
                theta += (beta_theta * g)[:, None] * psi_prev
            np.clip(theta, -cfg.theta_max, cfg.theta_max, out=theta)
            self.mu = mu
            self.t += 1
            self.w = self._mix(wt, ea, eb)
            if self.w is self.w_next:
                self.w_next = w
        self.has_prev = True
        self.a_prev, self.r_prev = a, r
        # Next actions, in s_next.
        nxt = 1 - cur
        rbf_into(s_next, self.centres, self.scratch_feats, self.feats[nxt])
        psi_next = self.psis[nxt]
        self.m = np.einsum("ij,ij->i", self.theta, psi_next)
        self.a = self.m + cfg.sigma * z
        self.s = s_next
        self.cur = nxt
        self.round += 1
        # Disagreement of the critics after consensus.
        dev = self.w - np.add.reduce(self.w, axis=0) / n
        d2 = np.einsum("ij,ij->i", dev, dev)
        return s, float(r.sum()) / n, math.sqrt(d2.sum() / n), math.sqrt(d2.max())


# ---------------------------------------------------------------------------- verify

def verify(path, tol):
    """Replays a marl-core trace; returns (ok, report dict)."""
    with open(path) as f:
        trace = json.load(f)
    if trace.get("format") != "netmarl-core-trace/1":
        raise ValueError(f"{path}: not a netmarl-core trace")
    cfg = Config.from_trace(trace["config"])
    if cfg.k != trace["k"]:
        raise ValueError(f"critic dimension {cfg.k} != trace's {trace['k']}")
    sim = NetSim(cfg, Env.from_trace(trace["env"]), trace["s0"], trace["z0"])
    worst = {}  # quantity -> (max abs diff, max scaled diff, round)

    def compare(name, mine, theirs, rnd):
        mine = np.asarray(mine, dtype=np.float64)
        theirs = np.asarray(theirs, dtype=np.float64)
        if mine.shape != theirs.shape:
            raise ValueError(f"round {rnd}: {name} has shape {mine.shape}, trace {theirs.shape}")
        diff = np.abs(mine - theirs)
        if not np.all(np.isfinite(diff)):
            diff = np.where(np.isfinite(diff), diff, np.inf)
        absd = float(diff.max()) if diff.size else 0.0
        scaled = float((diff / np.maximum(1.0, np.abs(theirs))).max()) if diff.size else 0.0
        old = worst.get(name, (0.0, 0.0, None))
        if scaled > old[1] or old[2] is None:
            worst[name] = (max(old[0], absd), scaled, rnd)
        else:
            worst[name] = (max(old[0], absd), old[1], old[2])

    first_fail = None
    for rec in trace["rounds"]:
        rnd = rec["round"]
        edges = np.asarray(rec["edges"], dtype=np.intp).reshape(-1, 2)
        s, mean_reward, dis, dis_max = sim.step(
            np.asarray(rec["z"]), np.asarray(rec["u"]), rec["xi"], edges[:, 0], edges[:, 1])
        compare("s", s, rec["s"], rnd)
        compare("mean_reward", mean_reward, rec["mean_reward"], rnd)
        compare("disagreement", [dis, dis_max], [rec["disagreement"], rec["disagreement_max"]], rnd)
        theirs_mix = rec["mix_disagreement"]
        if sim.mix_disagreement is None:
            if any(x is not None for x in theirs_mix):
                raise ValueError(f"round {rnd}: marl-core mixed, numpy did not")
        else:
            if any(x is None for x in theirs_mix):
                raise ValueError(f"round {rnd}: numpy mixed, marl-core did not")
            compare("mix_disagreement", sim.mix_disagreement, theirs_mix, rnd)
        compare("theta", sim.theta, rec["theta"], rnd)
        compare("w", sim.w, rec["w"], rnd)
        compare("mu", sim.mu, rec["mu"], rnd)
        if first_fail is None and any(v[1] > tol for v in worst.values()):
            first_fail = rnd
    max_abs = max(v[0] for v in worst.values())
    max_scaled = max(v[1] for v in worst.values())
    report = {
        "trace": path,
        "critic": cfg.critic,
        "actor": cfg.actor,
        "weights": cfg.weights,
        "n": cfg.n,
        "k": cfg.k,
        "rounds": len(trace["rounds"]),
        "max_abs_diff": max_abs,
        "max_scaled_diff": max_scaled,
        "tolerance": tol,
        "first_failing_round": first_fail,
        "per_quantity": {k: {"max_abs_diff": v[0], "max_scaled_diff": v[1], "round": v[2]}
                         for k, v in sorted(worst.items())},
        "ok": max_scaled <= tol,
    }
    return report["ok"], report


# ---------------------------------------------------------------------------- timing

class Draws:
    """This run's random draws, generated DRAW_BLOCK rounds at a time: the same distributions
    as marl-core's (N(0,1) exploration noise, U[0,1) reward noise, N(0,1) state noise, and a
    uniformly drawn set of round(2(N-1)) of the N(N-1)/2 pairs per round)."""

    # Above this many pairs one generator call per round beats ranking a block of keys.
    BLOCK_GRAPHS_MAX_PAIRS = 1000

    def __init__(self, n, rng):
        self.n, self.rng = n, rng
        self.pairs_a, self.pairs_b = (x.astype(np.intp) for x in np.triu_indices(n, 1))
        self.pairs = self.pairs_a.size
        self.edges = min(2 * (n - 1), self.pairs)
        self.block_graphs = self.pairs <= self.BLOCK_GRAPHS_MAX_PAIRS
        self.i = DRAW_BLOCK

    def _refill(self):
        rng, n = self.rng, self.n
        self.z = rng.standard_normal((DRAW_BLOCK, n))
        self.u = rng.random((DRAW_BLOCK, n))
        self.xi = rng.standard_normal(DRAW_BLOCK).tolist()
        if self.block_graphs:
            if self.edges < self.pairs:
                keys = rng.random((DRAW_BLOCK, self.pairs))
                picked = np.argpartition(keys, self.edges - 1, axis=1)[:, :self.edges]
            else:
                picked = np.broadcast_to(np.arange(self.pairs), (DRAW_BLOCK, self.pairs))
            self.ea = self.pairs_a[picked]
            self.eb = self.pairs_b[picked]
        self.i = 0

    def next(self):
        if self.i == DRAW_BLOCK:
            self._refill()
        i = self.i
        self.i += 1
        if self.block_graphs:
            ea, eb = self.ea[i], self.eb[i]
        else:
            picked = self.rng.choice(self.pairs, self.edges, replace=False, shuffle=False)
            ea, eb = self.pairs_a[picked], self.pairs_b[picked]
        return self.z[i], self.u[i], self.xi[i], ea, eb


def fresh_sim(cfg, env, rng):
    return NetSim(cfg, env, rng.standard_normal(), rng.standard_normal(cfg.n))


def run_rounds(cfg, env, rng, draws, sim, rounds):
    """Runs `rounds` rounds, restarting a diverged run; returns (sim, restarts)."""
    restarts = 0
    for _ in range(rounds):
        try:
            sim.step(*draws.next())
        except Diverged:
            restarts += 1
            sim = fresh_sim(cfg, env, rng)
    return sim, restarts


def time_steps(critic, n, steps, warmup, seed):
    rng = np.random.default_rng(seed)
    cfg = Config(n, critic=critic)
    env = Env.draw(n, rng)
    draws = Draws(n, rng)
    sim = fresh_sim(cfg, env, rng)
    sim, _ = run_rounds(cfg, env, rng, draws, sim, warmup)
    started = time.perf_counter()
    sim, restarts = run_rounds(cfg, env, rng, draws, sim, steps)
    seconds = time.perf_counter() - started
    return {"impl": "numpy", "workload": "sim-step", "critic": critic, "n": n, "rounds": steps,
            "seconds": seconds, "steps_per_s": steps / seconds, "restarts": restarts}


def time_replicate(steps, seed):
    rng = np.random.default_rng(seed)
    n = 20
    restarts = 0
    started = time.perf_counter()
    for critic, actor in REPLICATE_JOBS:
        cfg = Config(n, critic=critic, actor=actor, weights="metropolis")
        env = Env.draw(n, rng)
        draws = Draws(n, rng)
        sim = fresh_sim(cfg, env, rng)
        sim, r = run_rounds(cfg, env, rng, draws, sim, steps + 1)
        restarts += r
    seconds = time.perf_counter() - started
    rounds = len(REPLICATE_JOBS) * (steps + 1)
    return {"impl": "numpy", "workload": "replicate", "critic": "paper+compat", "n": n,
            "rounds": rounds, "seconds": seconds, "steps_per_s": rounds / seconds,
            "restarts": restarts, "definition": REPLICATE_DEFINITION,
            "jobs": [f"{c}/{a}/metropolis/{n}" for c, a in REPLICATE_JOBS]}


# ---------------------------------------------------------------------------- CLI

def csv(kind):
    return lambda s: [kind(x) for x in s.split(",") if x]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="mode", required=True)
    v = sub.add_parser("verify", help="replay a marl-core trace and compare")
    v.add_argument("traces", nargs="+")
    v.add_argument("--tol", type=float, default=1e-9,
                   help="max |numpy - rust| / max(1, |rust|) over every quantity and round")
    v.add_argument("--json", action="store_true")
    t = sub.add_parser("time", help="steps/s of the numpy implementation")
    t.add_argument("--n", type=csv(int), default=[5, 20, 100])
    t.add_argument("--critic", type=csv(str), default=["compat", "paper"])
    t.add_argument("--steps", type=int, default=2000, help="timed rounds per (critic, N); 0: skip")
    t.add_argument("--warmup", type=int, default=100)
    t.add_argument("--replicate-steps", type=int, default=2000)
    t.add_argument("--seed", type=int, default=1)
    t.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    try:
        return run(p, args)
    except (OSError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def run(p, args):
    if args.mode == "verify":
        ok_all = True
        for path in args.traces:
            ok, rep = verify(path, args.tol)
            ok_all &= ok
            if args.json:
                print(json.dumps(rep))
            else:
                print(f"{'ok  ' if ok else 'FAIL'} {path}: critic {rep['critic']}, actor "
                      f"{rep['actor']}, weights {rep['weights']}, N = {rep['n']}, "
                      f"{rep['rounds']} rounds: max abs diff {rep['max_abs_diff']:.3e}, "
                      f"max scaled diff {rep['max_scaled_diff']:.3e} (tol {args.tol:g})")
        return 0 if ok_all else 1
    if args.steps < 0 or args.warmup < 0 or args.replicate_steps < 0:
        p.error("--steps, --warmup and --replicate-steps must be >= 0")
    rows = []
    for critic in (args.critic if args.steps > 0 else []):
        for n in args.n:
            rows.append(time_steps(critic, n, args.steps, args.warmup, args.seed))
            if args.json:
                print(json.dumps(rows[-1]), flush=True)
    if args.replicate_steps > 0:
        rows.append(time_replicate(args.replicate_steps, args.seed))
        if args.json:
            print(json.dumps(rows[-1]), flush=True)
    if not args.json:
        print("| workload | critic | N | rounds | seconds | steps/s | us/step | restarts |")
        print("|---|---|---:|---:|---:|---:|---:|---:|")
        for r in rows:
            print(f"| {r['workload']} | {r['critic']} | {r['n']} | {r['rounds']} | "
                  f"{r['seconds']:.3f} | {r['steps_per_s']:.0f} | {1e6 / r['steps_per_s']:.2f} "
                  f"| {r['restarts']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
