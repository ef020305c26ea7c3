#!/usr/bin/env python3
"""A netmarl plant in Python, over eclipse-zenoh: it replaces `netmarl plant`.

It speaks the plant protocol of docs/PLANT-PROTOCOL.md: serves the run spec, holds the
plant's liveliness token, waits for the agents, prompts round 0, then every round
collects the agents' actions, applies them, sends each agent its private reward and
every agent the Step, and publishes a status line for dashboards. Two ways to close a
round, as the Rust plant: barrier (as soon as every live agent answered, or at the action
deadline) and clock (`--period-ms P`: every P ms, whatever arrived). A live agent's
missing action is held for up to 3 rounds, then 0; a gone agent's is 0 at once.

What it controls is one class: `PaperPlant` (the paper's plant,
`s' = phi*|s| + sum_i b_i a_i + sqrt(1 - phi^2) xi`, `r_i = -(k0_i + ka_i a_i^2 + ks_i s^2)
+ U(-0.5, 0.5)`) or `ReplayPlant` (`--replay TRACE`: a `netmarl sim --trace` recording
played back). Put your hardware I/O in a class with the same three methods (see the
README beside this file).

    plant.py --n 5 --listen tcp/0.0.0.0:7447                 # the paper's plant, N = 5
    plant.py --spec spec.json --listen tcp/0.0.0.0:7447      # serve this run spec
    plant.py --replay trace.jsonl --listen tcp/127.0.0.1:7447
    plant.py --n 5 --j0                                      # J(theta = 0) of this plant

Stops after `--rounds R` rounds (prints a JSON summary) or on SIGTERM / Ctrl-C (it saves
its state first when `--state-file` is given, and resumes from it on the next start).
"""

import argparse
import json
import math
import os
import random
import signal
import sys
import threading
import time
from collections import deque

import netmarl_wire as wire

# A live agent's missing action is held this many rounds in a row, then 0.
HOLD_ROUNDS = 3
# Rounds of the moving windows (rounds/s, averaged reward).
WINDOW = 100


def default_spec(run, n, seed):
    """The run spec the Rust plant serves by default for `n` agents (`netmarl spec --n N`
    prints the same; tests/py/python_plant.py checks that they agree)."""
    return {
        "v": wire.PROTOCOL_VERSION,
        "run": run,
        # What the agents need (docs/PLANT-PROTOCOL.md, section 4.2).
        "agents": {
            "n": n, "state_dim": 1, "action_dim": 1, "seed": seed, "sigma": 0.1,
            "critic": "compat", "actor": "epg", "weights": "uniform", "mixing": "weighted",
            "topology": "random", "t0": 1000.0, "critic_exponent": 0.65,
            "actor_exponent": 0.85, "theta_max": 10.0, "step_rule": "scaled",
        },
        "timing": {"gossip_deadline_ms": 400, "action_deadline_ms": 1000, "period_ms": 0,
                   "start_timeout_ms": 30000, "deadlines": "adaptive"},
        "checkpoint_every": 100,
        # What describes this plant alone; the agents never read it. A plant of your own
        # writes its own description here, or nothing.
        "plant": {"model": "paper", "phi": 0.9, "reward": "cost"},
    }


def require_version(spec):
    """Exits unless `spec` is of the protocol version this plant speaks (before any field
    of it is read: another version has another shape)."""
    if spec.get("v") != wire.PROTOCOL_VERSION:
        sys.exit(f"error: spec version {spec.get('v')}, this plant speaks {wire.PROTOCOL_VERSION}")


def paper_parameters(spec):
    """`phi` and the reward sign of the paper's plant: from a `"model": "paper"` plant
    section, else the Rust plant's defaults."""
    p = spec.get("plant") or {}
    if p.get("model") == "paper":
        return p["phi"], p["reward"]
    return 0.9, "cost"


class PaperPlant:
    """The paper's plant (Section V). Its gains are drawn from Python's generator seeded
    with `seed`: the same distribution as the Rust plant's, not the same numbers."""

    def __init__(self, n, phi, reward, seed):
        self.n, self.phi = n, phi
        self.sign = -1.0 if reward == "cost" else 1.0
        self.rng = random.Random(f"netmarl-python-plant/{seed}")
        self.b = [self.rng.random() for _ in range(n)]
        self.k = [(self.rng.random(), self.rng.random(), self.rng.random()) for _ in range(n)]
        self.s = self.rng.gauss(0.0, 1.0)

    def state(self):
        """The state the next actions are for."""
        return self.s

    def apply(self, actions, round_):
        """Applies the joint action for one period; returns (rewards, next state)."""
        s = self.s
        rewards = [self.expected_reward(i, s, a) + self.rng.uniform(-0.5, 0.5)
                   for i, a in enumerate(actions)]
        self.s = self.phi * abs(s) + sum(b * a for b, a in zip(self.b, actions)) \
            + math.sqrt(1.0 - self.phi ** 2) * self.rng.gauss(0.0, 1.0)
        return rewards, self.s

    def expected_reward(self, i, s, a):
        k0, ka, ks = self.k[i]
        return self.sign * (k0 + ka * a * a + ks * s * s)

    def save(self):
        return {"s": self.s, "rng": repr(self.rng.getstate())}

    def load(self, saved):
        import ast
        self.s = saved["s"]
        self.rng.setstate(ast.literal_eval(saved["rng"]))

    def j_zero(self, sigma, rollouts=16, steps=20000, burn_in=200):
        """Monte-Carlo J(theta = 0): the long-run averaged expected reward when every
        agent acts N(0, sigma^2) (the zero policy with its exploration)."""
        rng = random.Random(12345)
        total = 0.0
        for _ in range(rollouts):
            s, acc = rng.gauss(0.0, 1.0), 0.0
            for t in range(burn_in + steps):
                a = [sigma * rng.gauss(0.0, 1.0) for _ in range(self.n)]
                if t >= burn_in:
                    acc += sum(self.expected_reward(i, s, a[i]) for i in range(self.n)) / self.n
                s = self.phi * abs(s) + sum(b * x for b, x in zip(self.b, a)) \
                    + math.sqrt(1.0 - self.phi ** 2) * rng.gauss(0.0, 1.0)
            total += acc / steps
        return total / rollouts


class ReplayPlant:
    """Plays back a `netmarl sim --trace` recording: every state and reward as the
    simulator had them. The agents must send, bit for bit, the actions the simulator's
    agents took: `mismatches` counts the ones that differ."""

    def __init__(self, path):
        with open(path) as f:
            lines = [json.loads(line) for line in f if line.strip()]
        head = lines[0]
        self.spec, self.s = head["spec"], head["s0"]
        require_version(self.spec)
        self.rows = [r for r in lines[1:] if "round" in r]
        self.n = self.spec["agents"]["n"]
        self.mismatches = []

    def state(self):
        return self.s

    def apply(self, actions, round_):
        if round_ >= len(self.rows):
            raise RuntimeError(f"the trace ends at round {len(self.rows)}")
        row = self.rows[round_]
        if row["round"] != round_ or row["s"] != self.s:
            raise RuntimeError(f"trace out of step at round {round_}")
        if [wire.f64(a) for a in actions] != [wire.f64(a) for a in row["actions"]]:
            self.mismatches.append(round_)
        self.s = row["s_next"]
        return row["rewards"], self.s

    def save(self):
        return None  # a replay starts over: --state-file is not used

    def load(self, saved):
        raise RuntimeError("a replay does not resume: run it without --state-file")

    def j_zero(self, sigma):
        raise RuntimeError("--j0 is the paper's plant's; a replay has no dynamics of its own")


class Plant:
    """The protocol side: zenoh, the round loop, holds, status and the state file."""

    def __init__(self, args, spec, physics):
        import zenoh
        self.zenoh = zenoh
        self.args, self.spec, self.physics = args, spec, physics
        self.run = spec["run"]
        self.n = spec["agents"]["n"]
        timing = spec["timing"]
        self.deadline = timing["action_deadline_ms"] / 1e3
        self.period = timing["period_ms"] / 1e3
        self.start_timeout = timing["start_timeout_ms"] / 1e3
        self.checkpoint_every = spec["checkpoint_every"]
        self.prefix = f"netmarl/{self.run}"
        self.lock = threading.Condition()
        self.alive, self.ready = set(), set()
        self.round = 0               # the round being (or next to be) collected
        self.actions = {}            # agent -> Action of self.round (latest wins)
        self.held = [(0.0, 0.0)] * self.n
        self.missed = [0] * self.n
        self.rejected = {}
        self.stop = threading.Event()
        self.rewards = deque(maxlen=WINDOW)
        # The last tenth of a run with a round limit (its learned behaviour), else a window.
        self.tail = deque(maxlen=max(WINDOW, (args.rounds or 0) // 10))
        self.closes = deque(maxlen=WINDOW)
        self.reward_sum, self.reward_rounds = 0.0, 0
        self.missing_total, self.rounds_run = 0, 0
        self.overruns = 0  # clock ticks that came more than a period late
        self.edges = (0, 0)

    # --- zenoh -------------------------------------------------------------------------
    def open(self):
        z = self.zenoh
        conf = z.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("listen/endpoints", json.dumps(self.args.listen))
        conf.insert_json5("connect/endpoints", json.dumps(self.args.connect))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.args.multicast))
        # The agents' lease (`--lease-ms`, 1 s by default): a cut link is seen in a lease.
        conf.insert_json5("transport/link/tx/lease", str(self.args.lease_ms))
        conf.insert_json5("transport/link/tx/keep_alive", "4")
        self.session = z.open(conf)
        s, p = self.session, self.prefix
        self.spec_bytes = json.dumps(self.spec).encode()
        self.decls = [
            s.declare_queryable(f"{p}/spec", self.on_spec),
            s.liveliness().declare_subscriber(f"{p}/alive/agent/*", self.on_alive, history=True),
            s.liveliness().declare_subscriber(f"{p}/ready/agent/*", self.on_ready, history=True),
            s.declare_subscriber(f"{p}/action/*", self.on_action),
        ]
        # As the Rust plant (docs/PLANT-PROTOCOL.md, 1.3): per-round messages express and
        # droppable (a cut link must not stall the loop), best effort; the Prompt, which
        # starts every agent's chain of rounds, reliable.
        fast = dict(congestion_control=z.CongestionControl.DROP, express=True,
                    reliability=z.Reliability.BEST_EFFORT)
        self.pub_plant = s.declare_publisher(f"{p}/plant", **fast)
        self.pub_prompt = s.declare_publisher(f"{p}/plant", congestion_control=z.CongestionControl.DROP,
                                              express=True, reliability=z.Reliability.RELIABLE)
        self.pub_reward = [s.declare_publisher(f"{p}/reward/{i}", **fast) for i in range(self.n)]
        self.pub_status = s.declare_publisher(f"{p}/status/plant",
                                              congestion_control=z.CongestionControl.DROP)
        self.token = s.liveliness().declare_token(f"{p}/alive/plant")

    def close(self):
        for d in [self.token, *self.decls]:
            d.undeclare()
        self.session.close()

    def on_spec(self, query):
        query.reply(f"{self.prefix}/spec", self.spec_bytes,
                    encoding=self.zenoh.Encoding.APPLICATION_JSON)

    @staticmethod
    def agent_of(sample):
        try:
            return int(str(sample.key_expr).rsplit("/", 1)[1])
        except ValueError:
            return None

    def on_token(self, sample, into):
        i = self.agent_of(sample)
        if i is None or i >= self.n:
            return
        with self.lock:
            if sample.kind == self.zenoh.SampleKind.PUT:
                into.add(i)
            else:
                into.discard(i)
            self.lock.notify_all()

    def on_alive(self, sample):
        self.on_token(sample, self.alive)

    def on_ready(self, sample):
        self.on_token(sample, self.ready)

    def on_action(self, sample):
        i = self.agent_of(sample)
        try:
            if i is None:
                raise wire.Rejected("sender", str(sample.key_expr))
            msg = wire.decode_action(sample.payload.to_bytes(), i, self.n)
        except wire.Rejected as e:
            self.count(e.reason)
            return
        with self.lock:
            late = "stale" if msg.round < self.round else "future" if msg.round > self.round else None
            if late is None:
                self.actions[i] = msg
                self.lock.notify_all()
        if late:
            self.count(late)

    def count(self, reason):
        with self.lock:  # zenoh callbacks run on several threads
            n = self.rejected.get(reason, 0) + 1
            self.rejected[reason] = n
        if n & (n - 1) == 0:  # powers of two: a flood does not flood the log
            log(f"rejected {n} action(s) so far: {reason}")

    # --- rounds ------------------------------------------------------------------------
    def wait_for_agents(self):
        until = time.monotonic() + self.start_timeout
        with self.lock:
            while len(self.ready) < self.n and not self.stop.is_set():
                left = until - time.monotonic()
                if left <= 0:
                    break
                self.lock.wait(min(left, 0.2))
            # Nothing heard so far answers the Prompt about to go out.
            self.actions = {}
            log(f"starting: {len(self.ready)}/{self.n} agents ready, round {self.round}")

    def collect(self, close_at):
        """Waits for round `self.round`'s actions until `close_at` (barrier rounds close
        earlier, once every live agent answered); returns the applied joint action, the
        means, who was missing and who was alive."""
        with self.lock:
            while not self.stop.is_set():
                left = close_at - time.monotonic()
                if left <= 0:
                    break
                if self.period == 0 and self.alive and self.alive <= self.actions.keys():
                    break
                self.lock.wait(min(left, 0.2))
            got, self.actions = self.actions, {}
            alive = set(self.alive)
            self.round += 1  # the window moves on: round k+1's actions may come now
        actions, means, missing = [0.0] * self.n, [0.0] * self.n, []
        heard = intended = 0
        for i in range(self.n):
            m = got.get(i)
            if m is not None:
                # An action that arrived is applied, whatever the liveliness view says.
                self.held[i], self.missed[i] = (m.a, m.eta), 0
                heard, intended = heard + m.heard, intended + m.degree
            else:
                missing.append(i)
                self.missed[i] += 1
                if i not in alive or self.missed[i] > HOLD_ROUNDS:
                    self.held[i] = (0.0, 0.0)
            actions[i], means[i] = self.held[i]
        self.edges = (heard, intended)
        return actions, means, missing, alive

    def run_rounds(self):
        self.wait_for_agents()
        if self.stop.is_set():
            return
        self.pub_prompt.put(wire.encode_prompt(self.round, self.physics.state()))
        limit = self.args.rounds
        tick = last_log = time.monotonic()
        while not self.stop.is_set() and (limit is None or self.rounds_run < limit):
            # Clock rounds close on the grid `tick + P, tick + 2P, ...`; barrier rounds at
            # the action deadline from their start at the latest.
            close_at = tick + self.period if self.period > 0 else time.monotonic() + self.deadline
            k = self.round
            actions, means, missing, alive = self.collect(close_at)
            if self.stop.is_set():
                self.round = k
                break
            s = self.physics.state()
            rewards, s_next = self.physics.apply(actions, k)
            self.send_rewards(k, rewards)
            self.send_step(k, s, actions, means, s_next, missing)
            now = time.monotonic()
            self.record(k, sum(rewards) / self.n, s_next, missing, alive, now)
            if self.round % self.checkpoint_every == 0:
                self.save()
            if now - last_log >= 1.0:
                last_log = now
                log(f"round {self.round}: {self.rounds_per_second():.1f} rounds/s, reward (window) "
                    f"{self.window_reward():.4f}, missing actions {self.missing_total}, agents alive "
                    f"{len(alive)}/{self.n}, edges heard {self.edges[0]}/{self.edges[1]}")
            if self.period > 0:
                tick = close_at
                behind = time.monotonic() - (tick + self.period)
                if behind >= 0:  # overrun: skip the grid points already past
                    skipped = int(behind / self.period) + 1
                    self.overruns += skipped
                    tick += skipped * self.period
        self.save()

    def send_rewards(self, k, rewards):
        """Each agent's private reward for round k, on its own key (before the Step)."""
        for i, r in enumerate(rewards):
            self.pub_reward[i].put(wire.encode_reward(k, i, r))

    def send_step(self, k, s, actions, means, s_next, missing):
        """Round k applied: every agent learns the transition and acts for round k + 1."""
        self.pub_plant.put(wire.encode_step(k, s, actions, means, s_next, missing))

    def record(self, k, rbar, s_next, missing, alive, now):
        self.rounds_run += 1
        self.reward_sum += rbar
        self.reward_rounds += 1
        self.rewards.append(rbar)
        self.tail.append(rbar)
        self.closes.append(now)
        self.missing_total += len(missing)
        status = {
            "v": wire.PROTOCOL_VERSION, "round": self.round, "s": s_next, "reward": rbar,
            "reward_window": self.window_reward(),
            "reward_running": self.reward_sum / self.reward_rounds,
            "rounds_per_second": self.rounds_per_second(), "missing": len(missing),
            "alive": sorted(alive), "paused": False, "period_ms": int(self.period * 1e3),
            "tick_p50_ms": 0.0, "tick_p99_ms": 0.0, "edges_heard": self.edges[0],
            "edges_intended": self.edges[1],
        }
        self.pub_status.put(json.dumps(status).encode(),
                            encoding=self.zenoh.Encoding.APPLICATION_JSON)

    def window_reward(self):
        return sum(self.rewards) / max(len(self.rewards), 1)

    def rounds_per_second(self):
        if len(self.closes) < 2:
            return 0.0
        return (len(self.closes) - 1) / max(self.closes[-1] - self.closes[0], 1e-9)

    # --- the state file: a restart resumes where the plant stood -----------------------
    def save(self):
        path = self.args.state_file
        saved = self.physics.save()
        if not path or saved is None:
            return
        state = {"run": self.run, "round": self.round, "physics": saved,
                 "reward_sum": self.reward_sum, "reward_rounds": self.reward_rounds}
        tmp = f"{path}.tmp"
        with open(tmp, "w") as f:
            json.dump(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)

    def restore(self):
        path = self.args.state_file
        if not path or not os.path.exists(path) or self.args.fresh:
            return
        with open(path) as f:
            state = json.load(f)
        if state["run"] != self.run:
            sys.exit(f"error: {path} holds run {state['run']!r}, not {self.run!r} "
                     "(use another --state-file, or --fresh)")
        self.physics.load(state["physics"])
        self.round = state["round"]
        self.reward_sum, self.reward_rounds = state["reward_sum"], state["reward_rounds"]
        log(f"resumed from {path} at round {self.round}")

    def summary(self):
        return {"run": self.run, "n": self.n, "round": self.round, "rounds_run": self.rounds_run,
                "reward_running": self.reward_sum / max(self.reward_rounds, 1),
                "reward_window": self.window_reward(),
                "reward_tail": sum(self.tail) / max(len(self.tail), 1), "tail_rounds": len(self.tail),
                "missing_actions": self.missing_total, "overruns": self.overruns,
                "rejected": self.rejected,
                "finished": self.args.rounds is not None and self.rounds_run >= self.args.rounds}


def log(line):
    print(f"plant: {line}", file=sys.stderr, flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    what = ap.add_mutually_exclusive_group()
    what.add_argument("--n", type=int, help="agents (the paper's plant with the default spec)")
    what.add_argument("--spec", help="a run spec (JSON) to serve, e.g. `netmarl spec --n 5 > spec.json`")
    what.add_argument("--replay", help="a `netmarl sim --trace` recording to play back")
    ap.add_argument("--run", default="default", help="run id (with --n)")
    ap.add_argument("--seed", type=int, default=1, help="run seed (with --n)")
    ap.add_argument("--listen", action="append", default=[], help="endpoint to listen on (repeatable)")
    ap.add_argument("--connect", action="append", default=[], help="endpoint to dial (repeatable)")
    ap.add_argument("--multicast", action="store_true", help="zenoh multicast scouting (off by default)")
    ap.add_argument("--lease-ms", type=int, default=1000, help="link lease, the agents' --lease-ms")
    ap.add_argument("--rounds", type=int, help="stop after this many rounds")
    ap.add_argument("--state-file", help="save the plant's state here and resume from it")
    ap.add_argument("--fresh", action="store_true", help="ignore a saved state")
    ap.add_argument("--j0", action="store_true", help="print J(theta = 0) of this plant and exit")
    args = ap.parse_args()
    if args.replay:
        physics = ReplayPlant(args.replay)
        spec = physics.spec
        if args.rounds is None or args.rounds > len(physics.rows):
            args.rounds = len(physics.rows)
    else:
        if args.spec:
            with open(args.spec) as f:
                spec = json.load(f)
        else:
            spec = default_spec(args.run, args.n or 5, args.seed)
        require_version(spec)
        c = spec["agents"]
        if c.get("state_dim") != 1 or c.get("action_dim") != 1:
            sys.exit("error: this plant has a scalar state and scalar actions (state_dim = action_dim = 1)")
        phi, reward = paper_parameters(spec)
        physics = PaperPlant(c["n"], phi, reward, c["seed"])
    if args.j0:
        if args.replay:
            sys.exit("error: --j0 is the paper's plant's; a replay has no dynamics of its own")
        print(json.dumps({"n": physics.n, "j_zero": physics.j_zero(spec["agents"]["sigma"])}))
        return
    if not args.listen and not args.connect:
        sys.exit("error: give --listen (the agents dial it) and/or --connect")
    plant = Plant(args, spec, physics)
    plant.restore()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: plant.stop.set())
    plant.open()
    log(f"run {plant.run}: {plant.n} agents, listening on {args.listen}, "
        f"{'clock ' + str(plant.period * 1e3) + ' ms' if plant.period else 'barrier rounds'}")
    try:
        plant.run_rounds()
    finally:
        with plant.lock:
            plant.lock.notify_all()
        plant.close()
    out = plant.summary()
    if isinstance(physics, ReplayPlant):
        out["replayed"] = plant.rounds_run
        out["action_mismatches"] = physics.mismatches[:20]
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
