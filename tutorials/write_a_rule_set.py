"""# Write a rule set, load it, verify it on 3x2, watch its GIF

A rule set is data: a plain-text file of ASCII patterns centred on the current module `@`.
This tutorial writes the paper's five eastward rules out by hand, loads them (the loader
checks every move against the physics and that no two rules can match one neighbourhood),
runs them in the simulator, proves them on a 3x2 robot over every round-robin schedule, and
films them.

Run it (about 20 s; most of it is compiling the kernels on first use):

```sh
.venv/bin/python tutorials/write_a_rule_set.py --out tutorial-out/
```

It prints the simulator's summary, the verifier's verdicts with the number of states, the
shortest counterexample of the same rules under fully asynchronous scheduling (the split of the
paper's Lemma 3), and where it wrote the GIF.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ca_env.core.render import frame_ranges, render_rgb, save_gif
from ca_env.core.simulator import Simulator
from ca_env.rulelang import RuleFileError, load_rules, parse_rules
from ca_env.verify import format_trace, verify

# The caterpillar tread: climb the west face (R1), round the NW corner (R2), ride east along the
# top (R3), round the NE corner (R4), slide down the east face (R5). Rows run north to south.
MY_RULES = """\
name: my-five
exclusive: yes

rule R1: move N     # climb the west face; (+2,+1) keeps a climber from overtaking
    ? . # #
    . @ # ?
    ? ? ? ?

rule R2: move NE    # round the north-west corner, leaving a free cell to the next rider
    ? . . .
    . @ # ?
    ? ? ? ?

rule R3: move E     # ride east along the top, one free cell to the rider ahead
    ? ? ? ?
    n @ . .
    ? # # ?

rule R4: move SE    # round the north-east corner
    ? ? ?
    n @ .
    ? # .

rule R5: move S     # slide down the east face
    ? ? ?
    # @ ?
    # . ?
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0].lstrip("# "))
    parser.add_argument("--out", default="tutorial-out", help="folder for the rule file and the GIF")
    parser.add_argument("--rounds", type=int, default=200, help="simulated rounds")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    # 1. Write the file and load it. load_rules takes a shipped name or a path.
    path = out / "my-five.rules"
    path.write_text(MY_RULES, encoding="utf-8")
    rules = load_rules(path)
    print(f"loaded {rules.name}: {len(rules.rules)} rules {rules.rule_names}, reads x +-{rules.radius_x}")

    # A mistake is reported as file:line:col: message. Here R3 forgets to test its target empty.
    try:
        parse_rules(MY_RULES.replace("n @ . .", "n @ ? ."), source="broken.rules")
    except RuleFileError as exc:
        print(f"the loader refuses a broken copy: {exc}")

    # 2. Simulate: 64 worlds of 10x5 under random round-robin, batch axis first.
    sim = Simulator(rules, shape="10x5", batch=64, seed=0)
    sim.run(args.rounds)
    s = sim.summary(0)
    print(f"10x5, {s.rounds} rounds: velocity {s.velocity:.4f}, split: {s.disconnected_round}")

    # 3. Verify on 3x2: every state reachable under every round-robin schedule.
    result = verify(rules, "3x2", scheduler="round-robin")
    print(
        f"verify 3x2 round-robin: {result.states} states, {result.transitions} transitions, {result.verdicts}"
    )
    assert result.all_hold, result.verdicts

    # The same rules under fully asynchronous scheduling: Lemma 3's split, as the shortest trace.
    result = verify(rules, "3x2", scheduler="async")
    print(f"verify 3x2 async: {result.states} states, {result.verdicts}")
    if "safety" in result.traces:
        print(format_trace(result.traces["safety"], result.terrain_obj, idle_lines=False))

    # 4. Film it: one frame every 2 rounds, one fixed window so the frames line up.
    sim = Simulator(rules, shape="6x3", seed=1)
    snaps = [sim.world.pos[0].copy()]
    for _ in range(args.rounds // 2):
        sim.run(2)
        snaps.append(sim.world.pos[0].copy())
    xr, yr = frame_ranges(snaps, sim.world.terrain)
    states = sim.world.state[0]
    frames = [render_rgb(p, states, sim.world.terrain, x_range=xr, y_range=yr) for p in snaps]
    gif = out / "my-five.gif"
    save_gif(frames, gif)
    print(f"wrote {gif} ({len(frames)} frames)")


if __name__ == "__main__":
    main()
