"""The netmarl plant protocol's per-round messages, in Python (no dependency).

docs/PLANT-PROTOCOL.md describes every message to the byte; this module is that
description as code. The per-round messages are postcard 1.x (the Rust `postcard` crate's
stable wire format): unsigned integers as varints (7 bits per byte, least significant
group first, high bit set on every byte but the last), f64 as its 8 bytes little-endian,
a list as a varint length and then its elements, an enum as a varint variant index and
then its fields, a struct as its fields in order with no names and no padding.

    encode_prompt(round, s)                          -> bytes   (plant -> agents, key `plant`)
    encode_step(round, s, actions, means, s_next, missing) -> bytes (key `plant`)
    encode_reward(round, agent, reward)               -> bytes   (key `reward/<agent>`)
    decode_action(data, key_agent, n)                 -> Action  (key `action/<agent>`)

`decode_action` applies the checks the Rust plant applies (size, shape, version, sender,
finiteness, dimensions) and raises `Rejected(reason)` with the reason names the Rust roles
count on /metrics. The round window is the caller's business (only the round being
collected is accepted).
"""

import math
import struct
from dataclasses import dataclass

PROTOCOL_VERSION = 5

# The variant indices of the plant's message (the order of `PlantMsg`'s variants).
PROMPT = 0
STEP = 1

# The largest action message the agents' decoder accepts, bytes (the same cap here).
ACTION_BYTES_MAX = 64


class Rejected(ValueError):
    """A message refused; `reason` is one of: too_large, malformed, version, sender,
    non_finite, dimension (the names the Rust roles count)."""

    def __init__(self, reason, detail=""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def varint(x):
    """An unsigned integer as a postcard varint."""
    if x < 0:
        raise ValueError("varints are unsigned")
    out = bytearray()
    while True:
        byte = x & 0x7F
        x >>= 7
        if x:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def f64(x):
    return struct.pack("<d", x)


def f64_list(xs):
    return varint(len(xs)) + b"".join(f64(x) for x in xs)


def encode_prompt(round_, s, v=PROTOCOL_VERSION):
    """`PlantMsg::Prompt`: "act in state `s` for round `round_`"."""
    return varint(PROMPT) + varint(v) + varint(round_) + f64(s)


def encode_step(round_, s, actions, means, s_next, missing, v=PROTOCOL_VERSION):
    """`PlantMsg::Step`: round `round_` was applied: `(s, actions, means) -> s_next`."""
    return (varint(STEP) + varint(v) + varint(round_) + f64(s) + f64_list(actions)
            + f64_list(means) + f64(s_next) + varint(len(missing))
            + b"".join(varint(i) for i in missing))


def encode_reward(round_, agent, reward, v=PROTOCOL_VERSION):
    """`RewardMsg`: agent `agent`'s private reward for round `round_`."""
    return varint(v) + varint(round_) + varint(agent) + f64(reward)


class Reader:
    """Reads postcard values off a byte string; a short or overlong input is malformed."""

    def __init__(self, data):
        self.data = bytes(data)
        self.at = 0

    def varint(self, max_bytes):
        x, shift = 0, 0
        for i in range(max_bytes):
            if self.at >= len(self.data):
                raise Rejected("malformed", "truncated varint")
            byte = self.data[self.at]
            self.at += 1
            x |= (byte & 0x7F) << shift
            if not byte & 0x80:
                return x
            shift += 7
        raise Rejected("malformed", "varint too long")

    def u32(self):
        x = self.varint(5)
        if x >= 1 << 32:
            raise Rejected("malformed", "u32 out of range")
        return x

    def u64(self):
        x = self.varint(10)
        if x >= 1 << 64:
            raise Rejected("malformed", "u64 out of range")
        return x

    def f64(self):
        if self.at + 8 > len(self.data):
            raise Rejected("malformed", "truncated f64")
        (x,) = struct.unpack_from("<d", self.data, self.at)
        self.at += 8
        return x

    def end(self):
        if self.at != len(self.data):
            raise Rejected("malformed", f"{len(self.data) - self.at} trailing bytes")


@dataclass
class Action:
    """`ActionMsg`: agent `agent`'s action `a` for round `round`, drawn around mean `eta`;
    `degree` and `heard` are its intended and heard gossip neighbours in its last round."""
    v: int
    round: int
    agent: int
    a: float
    eta: float
    degree: int
    heard: int


def decode_action(data, key_agent, n):
    """Decodes the action received on key `action/<key_agent>` in a run of `n` agents."""
    if len(data) > ACTION_BYTES_MAX:
        raise Rejected("too_large", f"{len(data)} bytes")
    r = Reader(data)
    msg = Action(r.u32(), r.u64(), r.u64(), r.f64(), r.f64(), r.u64(), r.u64())
    r.end()
    if msg.v != PROTOCOL_VERSION:
        raise Rejected("version", f"version {msg.v}")
    if msg.agent != key_agent or key_agent >= n:
        raise Rejected("sender", f"agent {msg.agent} on key action/{key_agent}")
    if not (math.isfinite(msg.a) and math.isfinite(msg.eta)):
        raise Rejected("non_finite")
    if msg.degree >= n or msg.heard > msg.degree:
        raise Rejected("dimension", f"degree {msg.degree}, heard {msg.heard}")
    return msg


def decode_plant(data):
    """Decodes a plant message (for tools and tests): a dict with `kind` 'prompt' or
    'step' and the fields by name."""
    r = Reader(data)
    kind = r.u32()
    if kind == PROMPT:
        msg = {"kind": "prompt", "v": r.u32(), "round": r.u64(), "s": r.f64()}
    elif kind == STEP:
        msg = {"kind": "step", "v": r.u32(), "round": r.u64(), "s": r.f64()}
        msg["actions"] = [r.f64() for _ in range(r.u64())]
        msg["means"] = [r.f64() for _ in range(r.u64())]
        msg["s_next"] = r.f64()
        msg["missing"] = [r.u64() for _ in range(r.u64())]
    else:
        raise Rejected("malformed", f"variant {kind}")
    r.end()
    return msg


def decode_reward(data):
    """Decodes a reward message (for tools and tests)."""
    r = Reader(data)
    msg = {"v": r.u32(), "round": r.u64(), "agent": r.u64(), "reward": r.f64()}
    r.end()
    return msg


def encode_action(round_, agent, a, eta, degree=0, heard=0, v=PROTOCOL_VERSION):
    """`ActionMsg` (what an agent sends; for tests and probes)."""
    return (varint(v) + varint(round_) + varint(agent) + f64(a) + f64(eta) + varint(degree)
            + varint(heard))
