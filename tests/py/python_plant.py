#!/usr/bin/env python3
"""The agents driven by a plant written in Python (examples/plant-python/plant.py).

Five checks, against real `netmarl agent` processes on loopback (every agent given only
the plant's locator, `--discovery gossip`) or `netmarl plant-check`'s probes:

0. wire: examples/plant-python/netmarl_wire.py encodes the worked examples of
   docs/PLANT-PROTOCOL.md byte for byte as the Rust encoder does (the hex strings of
   protocol/tests/wire_bytes.rs) and refuses malformed actions;
1. spec: the Python plant's default run spec is the one `netmarl spec` prints;
2. replay: `netmarl sim --trace` records a run; the Python plant plays it back to N
   agent daemons, which must send every recorded action and end with the simulator's
   theta, w and mu bit for bit (compat and paper critics);
3. plant-check: `netmarl plant-check` passes the Rust plant and the Python plant, in
   barrier and in clock rounds, and the Rust plant in secure mode with each probe on its
   agent's credentials (reward privacy checked; with the ACL switched off it fails); it
   fails tests/py/broken_plant.py's two faults (a reward on another agent's key, a Step
   out of order) on the check each breaks;
4. learn: N = 5 agents against the Python plant's own dynamics for `--rounds` rounds;
   the averaged reward over the last tenth of the run must beat the plant's J(theta = 0)
   (its zero policy with exploration) by `--margin`. Measured 2026-12-18 on this machine
   with the default 6,000 rounds: tail -0.691 against J(0) = -0.977 (+0.286), and -0.574
   after 8,000 rounds. The run is deterministic when no message is lost (the plant's
   noise is seeded, the agents are deterministic), so the margin 0.1, a third of the
   measured gain, only has to absorb the rounds where timing costs a gossip message.

Usage: tests/py/python_plant.py --bin target/debug/netmarl [--only wire|spec|replay|plant-check|learn]
Exits non-zero with the reason on a failure.
"""

import argparse
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.request

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PLANT = os.path.join(ROOT, "examples", "plant-python", "plant.py")
sys.path.insert(0, os.path.dirname(PLANT))
import plant as pyplant  # noqa: E402  (the example, imported for its default spec)


def free_port(kind=socket.SOCK_STREAM):
    """A port free on 127.0.0.1 (UDP for QUIC endpoints), to hand to a process."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bits(xs):
    return [struct.pack("<d", x) for x in xs]


class Run:
    """A Python plant and N agent daemons, killed on exit."""

    def __init__(self, bin_, tmp, run, n, plant_args):
        os.makedirs(tmp, exist_ok=True)
        self.tmp, self.procs, self.http = tmp, [], []
        try:
            self.start(bin_, run, n, plant_args)
        except BaseException:
            self.stop()
            raise

    def start(self, bin_, run, n, plant_args):
        tmp = self.tmp
        ep = f"tcp/127.0.0.1:{free_port()}"
        self.plant = subprocess.Popen([sys.executable, PLANT, *plant_args, "--listen", ep],
                                      stdout=subprocess.PIPE, stderr=open(f"{tmp}/plant.log", "w"),
                                      text=True, start_new_session=True)
        self.procs.append(self.plant)
        for i in range(n):
            port = free_port()
            self.http.append(f"http://127.0.0.1:{port}")
            self.procs.append(subprocess.Popen(
                [bin_, "agent", "--id", str(i), "--run", run, "--connect", ep, "--discovery", "gossip",
                 "--http", f"127.0.0.1:{port}", "--data-dir", f"{tmp}/agent{i}", "--fresh"],
                stdout=subprocess.DEVNULL, stderr=open(f"{tmp}/agent{i}.log", "w"),
                start_new_session=True))

    def plant_summary(self, timeout):
        try:
            out, _ = self.plant.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            sys.exit(f"FAIL: the Python plant did not finish within {timeout} s; logs in {self.tmp}")
        if self.plant.returncode != 0:
            sys.exit(f"FAIL: the Python plant exited with {self.plant.returncode}; logs in {self.tmp}")
        return json.loads(out.strip().splitlines()[-1])

    def agent_state(self, i, want, timeout=60):
        """Agent i's state once `want` holds and two reads 0.3 s apart agree (an agent
        reports its round before the round's last mix is done)."""
        deadline = time.time() + timeout
        last = prev = None
        while time.time() < deadline:
            try:
                last = json.load(urllib.request.urlopen(f"{self.http[i]}/state", timeout=2))
                key = [last.get(f) for f in ("round", "steps", "theta", "w", "mu")]
                if want(last) and prev == key:
                    return last
                prev = key if want(last) else None
            except OSError:
                pass
            time.sleep(0.3)
        sys.exit(f"FAIL: agent {i} never reached the expected state: last {str(last)[:300]}; logs in {self.tmp}")

    def stop(self):
        for p in self.procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)


def rust_vectors():
    """The worked examples' hex strings, read from protocol/tests/wire_bytes.rs (the Rust
    test pins them against the Rust encoder and docs/PLANT-PROTOCOL.md)."""
    import re
    with open(os.path.join(ROOT, "protocol", "tests", "wire_bytes.rs")) as f:
        text = f.read()
    out = {}
    for name, body in re.findall(r'const (\w+)_HEX: &str = "((?:[^"\\]|\\\n)*)";', text):
        out[name] = bytes.fromhex(re.sub(r"[\s\\]", "", body))
    return out


def check_wire(a):
    import netmarl_wire as wire
    v = rust_vectors()
    ours = {
        "PROMPT": wire.encode_prompt(300, 0.1),
        "STEP": wire.encode_step(300, 0.1, [0.0, -0.375], [0.0, -0.25], 1.5, [0]),
        "REWARD": wire.encode_reward(300, 1, -2.75),
        "ACTION": wire.encode_action(301, 1, 0.625, 0.5, degree=1, heard=1),
    }
    for name, b in ours.items():
        if v.get(name) != b:
            sys.exit(f"FAIL: netmarl_wire's {name} is {b.hex()}, the Rust encoder's {v.get(name, b'').hex()}")
    act = wire.decode_action(v["ACTION"], 1, 2)
    if (act.round, act.agent, act.a, act.eta, act.degree, act.heard) != (301, 1, 0.625, 0.5, 1, 1):
        sys.exit(f"FAIL: netmarl_wire decoded the Rust action as {act}")
    if wire.decode_plant(v["STEP"])["actions"] != [0.0, -0.375] or wire.decode_reward(v["REWARD"])["agent"] != 1:
        sys.exit("FAIL: netmarl_wire decodes the Rust Step or reward differently")
    for bad, reason in [(v["ACTION"] + b"\0", "malformed"), (v["ACTION"][:-1], "malformed"),
                        (bytes([wire.PROTOCOL_VERSION + 1]) + v["ACTION"][1:], "version")]:
        try:
            wire.decode_action(bad, 1, 2)
            sys.exit(f"FAIL: netmarl_wire accepted a {reason} action")
        except wire.Rejected as e:
            if e.reason != reason:
                sys.exit(f"FAIL: netmarl_wire refused a {reason} action as {e.reason}")
    try:
        wire.decode_action(v["ACTION"], 0, 2)
        sys.exit("FAIL: netmarl_wire accepted agent 1's action on agent 0's key")
    except wire.Rejected as e:
        assert e.reason == "sender", e.reason
    print(f"ok: netmarl_wire encodes {', '.join(ours)} byte for byte as the Rust encoder "
          "(protocol/tests/wire_bytes.rs) and refuses a trailing byte, a short message, another version and a forged sender")


def check_spec(a):
    for n, seed in [(5, 1), (20, 7)]:
        rust = json.loads(subprocess.check_output([a.bin, "spec", "--n", str(n), "--seed", str(seed),
                                                   "--run", "r1"]))
        py = pyplant.default_spec("r1", n, seed)
        if rust != py:
            sys.exit(f"FAIL: the Python plant's default spec differs from `netmarl spec`:\n{py}\n{rust}")
    print("ok: the Python plant's default spec is `netmarl spec`'s (N = 5 and 20)")


def replay(a, tmp, run, n, trace, rounds):
    """Plays `trace` back to n agents: (plant summary, differences from the trace's final
    agents as `agent i: field` strings)."""
    with open(trace) as f:
        final = json.loads(f.readlines()[-1])["agents"]
    r = Run(a.bin, tmp, run, n, ["--replay", trace])
    differ = []
    try:
        out = r.plant_summary(a.timeout)
        for i, want in enumerate(final):
            st = r.agent_state(i, lambda s: s.get("steps") == rounds - 1 and s.get("round") == rounds)
            differ += [f"agent {i}: {f}" for f in ("theta", "w") if bits(st[f]) != bits(want[f])]
            differ += [f"agent {i}: mu" for _ in [0] if bits([st["mu"]]) != bits([want["mu"]])]
    finally:
        r.stop()
    return out, differ


def check_replay(a, critic):
    n, rounds, run = 4, a.replay_rounds, f"replay{critic}{os.getpid()}"
    tmp = tempfile.mkdtemp(prefix=f"netmarl-replay-{critic}-")
    trace = f"{tmp}/trace.jsonl"
    subprocess.run([a.bin, "sim", "--run", run, "--n", str(n), "--critic", critic, "--weights", "metropolis",
                    "--rounds", str(rounds), "--trace", trace], check=True, stdout=subprocess.DEVNULL)
    out, differ = replay(a, f"{tmp}/run", run, n, trace, rounds)
    if out["replayed"] != rounds or out["missing_actions"] != 0 or out["action_mismatches"] or differ:
        sys.exit(f"FAIL: replay ({critic}): {out}, differs from the simulator in {differ}; logs in {tmp}")
    print(f"ok: a Python plant replaying `netmarl sim --trace` ({critic} critic, N = {n}, {rounds} rounds) "
          f"drove {n} agent daemons to the simulator's theta, w and mu bit for bit; "
          f"every one of the {n * rounds} actions matched")
    if critic != "compat":
        return
    # The control: the same trace with agent 1's reward of round 100 one ulp off must end
    # elsewhere (the comparison sees a one-bit difference in what an agent was sent).
    with open(trace) as f:
        lines = [json.loads(line) for line in f]
    r = lines[1 + 100]["rewards"]
    r[1] = struct.unpack("<d", struct.pack("<q", struct.unpack("<q", struct.pack("<d", r[1]))[0] + 1))[0]
    with open(f"{tmp}/tampered.jsonl", "w") as f:
        f.writelines(json.dumps(line) + "\n" for line in lines)
    _, differ = replay(a, f"{tmp}/tampered", run, n, f"{tmp}/tampered.jsonl", rounds)
    if not differ:
        sys.exit(f"FAIL: a reward one ulp off left every agent bit-identical: the comparison sees nothing; logs in {tmp}")
    print(f"ok: the control: one reward one ulp off changes {len(differ)} of the {3 * n} compared fields")


def check_learning(a):
    n, run = 5, f"pylearn{os.getpid()}"
    tmp = tempfile.mkdtemp(prefix="netmarl-python-plant-")
    j0 = json.loads(subprocess.check_output([sys.executable, PLANT, "--n", str(n), "--run", run, "--j0"]))
    r = Run(a.bin, tmp, run, n, ["--n", str(n), "--run", run, "--rounds", str(a.rounds)])
    started = time.time()
    try:
        out = r.plant_summary(a.timeout)
    finally:
        r.stop()
    gain = out["reward_tail"] - j0["j_zero"]
    line = (f"N = {n}, {out['rounds_run']} rounds in {time.time() - started:.0f} s: averaged reward over the "
            f"last {out['tail_rounds']} rounds {out['reward_tail']:.4f}, J(theta = 0) {j0['j_zero']:.4f} "
            f"(+{gain:.3f}), missing actions {out['missing_actions']}")
    if not out["finished"] or gain < a.margin:
        sys.exit(f"FAIL: agents against the Python plant did not learn: {line}; logs in {tmp}")
    print(f"ok: agents learn against the Python plant: {line}")


def plant_check(a, plant_cmd, run, tmp, name, scheme="tcp", check_args=()):
    """Starts a plant (`plant_cmd` + --listen EP) and runs `netmarl plant-check` on it:
    (exit code, the check's output)."""
    os.makedirs(tmp, exist_ok=True)
    ep = f"{scheme}/127.0.0.1:{free_port(socket.SOCK_DGRAM if scheme == 'quic' else socket.SOCK_STREAM)}"
    p = subprocess.Popen([*plant_cmd, "--listen", ep], stdout=subprocess.DEVNULL,
                         stderr=open(f"{tmp}/{name}.log", "w"), start_new_session=True)
    try:
        c = subprocess.run([a.bin, "plant-check", "--run", run, "--connect", ep, *check_args],
                           capture_output=True, text=True, timeout=a.timeout)
    finally:
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(timeout=20)
    return c.returncode, c.stdout + c.stderr


def without_acl(src, dst):
    """A copy of key set `src` whose configs have the access-control list switched off."""
    import shutil
    shutil.copytree(src, dst)
    for name in os.listdir(dst):
        if name.endswith(".json5"):
            path = os.path.join(dst, name)
            with open(path) as f:
                body = "".join(line for line in f if not line.lstrip().startswith("//"))
            conf = json.loads(body)
            conf["access_control"]["enabled"] = False
            with open(path, "w") as f:
                json.dump(conf, f)


def check_secure(a, tmp, n, run):
    """The Rust plant in secure mode: each probe on its agent's credentials receives its
    own reward only; the same key set with the ACL switched off fails that check."""
    keys = f"{tmp}/keys"
    subprocess.run([a.bin, "keys", "--agents", str(n), "--run", run, "--out", keys], check=True,
                   stdout=subprocess.DEVNULL)
    without_acl(keys, f"{tmp}/keys-open")
    for k, (dir_, want) in enumerate([(keys, 0), (f"{tmp}/keys-open", 1)]):
        cmd = [a.bin, "plant", "--n", str(n), "--run", run, "--zenoh-config", f"{dir_}/plant.json5",
               "--data-dir", f"{tmp}/secure{k}", "--fresh"]
        rc, out = plant_check(a, cmd, run, tmp, f"secure{k}", scheme="quic", check_args=["--keys", dir_])
        row = next((line for line in out.splitlines() if line.startswith("| reward privacy |")), "")
        if want == 0 and (rc != 0 or "| PASS |" not in row):
            sys.exit(f"FAIL: plant-check on the secure Rust plant exited {rc}:\n{out}\nlogs in {tmp}")
        if want == 1 and (rc != 1 or "| FAIL |" not in row or "credentials) received agent" not in row):
            sys.exit(f"FAIL: with the ACL off, plant-check did not see rewards reach other agents ({rc}):\n{out}")
        what = "passes the secure Rust plant (each probe on its agent's credentials)" if want == 0 else \
            "fails the same plant with the ACL switched off"
        print(f"ok: plant-check {what}: {row[:150]}")


def check_plant_check(a):
    """`netmarl plant-check` passes the Rust plant and the Python plant (barrier and clock
    rounds) and fails each deliberately broken plant on the check its fault breaks."""
    tmp = tempfile.mkdtemp(prefix="netmarl-plant-check-")
    n, run = 4, f"pc{os.getpid()}"
    with open(f"{tmp}/clock.json", "w") as f:
        f.write(subprocess.check_output([a.bin, "spec", "--n", str(n), "--run", run, "--period-ms", "20",
                                         "--gossip-deadline-ms", "5", "--action-deadline-ms", "15"], text=True))
    py = [sys.executable, PLANT]
    good = {
        "the Rust plant": [a.bin, "plant", "--n", str(n), "--run", run, "--data-dir", f"{tmp}/rust", "--fresh"],
        "the Rust plant, clock rounds": [a.bin, "plant", "--n", str(n), "--run", run, "--period-ms", "20",
                                         "--gossip-deadline-ms", "5", "--action-deadline-ms", "15",
                                         "--data-dir", f"{tmp}/rust-clock", "--fresh"],
        "the Python plant": [*py, "--n", str(n), "--run", run],
        "the Python plant, clock rounds": [*py, "--spec", f"{tmp}/clock.json"],
    }
    for k, (name, cmd) in enumerate(good.items()):
        rc, out = plant_check(a, cmd, run, tmp, f"good{k}")
        if rc != 0 or "plant-check: PASS" not in out:
            sys.exit(f"FAIL: plant-check on {name} exited {rc}:\n{out}\nlogs in {tmp}")
        print(f"ok: plant-check passes {name}: {out.strip().splitlines()[-1]}")
    check_secure(a, tmp, n, run)
    broken = os.path.join(os.path.dirname(os.path.abspath(__file__)), "broken_plant.py")
    for fault, check, says in [("wrong-reward", "rewards", "a reward for another agent on agent 1's key"),
                               ("out-of-order", "round order", "where round")]:
        rc, out = plant_check(a, [sys.executable, broken, fault, "--n", str(n), "--run", run], run, tmp, fault)
        row = next((line for line in out.splitlines() if line.startswith(f"| {check} |")), "")
        if rc != 1 or "| FAIL |" not in row or says not in row:
            sys.exit(f"FAIL: plant-check on a plant with fault {fault} exited {rc}, row {row!r}:\n{out}")
        print(f"ok: plant-check fails the {fault} plant on {check!r}: {row[:160]}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bin", default="target/debug/netmarl")
    ap.add_argument("--only", choices=["wire", "spec", "replay", "plant-check", "learn"])
    ap.add_argument("--rounds", type=int, default=6000, help="learning run length")
    ap.add_argument("--replay-rounds", type=int, default=300)
    ap.add_argument("--margin", type=float, default=0.1)
    ap.add_argument("--timeout", type=float, default=240.0)
    a = ap.parse_args()
    if a.only in (None, "wire"):
        check_wire(a)
    if a.only in (None, "spec"):
        check_spec(a)
    if a.only in (None, "replay"):
        for critic in ("compat", "paper"):
            check_replay(a, critic)
    if a.only in (None, "plant-check"):
        check_plant_check(a)
    if a.only in (None, "learn"):
        check_learning(a)


if __name__ == "__main__":
    main()
