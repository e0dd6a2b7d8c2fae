"""Print ASCII snapshots of one world: ``peek.py RULES SHAPE TERRAIN ROUNDS EVERY [SEED]``."""

import sys

from ca_env.core import kernels as K
from ca_env.core.render import render_ascii
from ca_env.core.simulator import Simulator
from ca_env.rulelang import load_rules

rules, shape, terrain, rounds, every = sys.argv[1:6]
seed = int(sys.argv[6]) if len(sys.argv) > 6 else 0
sim = Simulator(load_rules(rules), shape=shape, terrain=terrain, seed=seed)
w = sim.world
for _ in range(int(rounds) // int(every)):
    sim.run(int(every))
    s = w.stats[0]
    print(
        f"round {sim.rounds} split={s[K.S_SPLIT]} dead={s[K.S_DEADLOCK]} rules={dict(zip(sim.rules.rule_names, sim.rule_counts[0].tolist(), strict=True))}"
    )
    print(render_ascii(w.pos[0], w.state[0], w.terrain))
