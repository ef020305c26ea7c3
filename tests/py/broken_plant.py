#!/usr/bin/env python3
"""examples/plant-python/plant.py with one deliberate protocol fault, for the negative
tests of `netmarl plant-check` (tests/py/python_plant.py):

    broken_plant.py wrong-reward  ARGS...   agent 0's reward goes out on agent 1's key
    broken_plant.py out-of-order  ARGS...   every 5th round, the previous Step again first

ARGS are plant.py's.
"""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..",
                                "examples", "plant-python"))
import netmarl_wire as wire  # noqa: E402
import plant  # noqa: E402


class WrongReward(plant.Plant):
    def send_rewards(self, k, rewards):
        for i, r in enumerate(rewards):
            self.pub_reward[1 if i == 0 else i].put(wire.encode_reward(k, i, r))


class OutOfOrder(plant.Plant):
    last = None

    def send_step(self, k, s, actions, means, s_next, missing):
        if self.last is not None and k % 5 == 0:
            self.pub_plant.put(self.last)
        self.last = wire.encode_step(k, s, actions, means, s_next, missing)
        self.pub_plant.put(self.last)


if __name__ == "__main__":
    fault = sys.argv.pop(1)
    plant.Plant = {"wrong-reward": WrongReward, "out-of-order": OutOfOrder}[fault]
    plant.main()
