# BenchMARL task ca_env/locomotion_spaced: the 10x5 robot on flat ground (ca_env/Locomotion-v1)
# with one step a round: in each round only the modules of one (x mod 3, y mod 3) class drawn per
# world may move, so every round is one valid sequential schedule, and the local shield masks
# moves that could split the robot. Under v1's own schedule ("turns") a round of this robot takes
# about 33 steps (one batch of far-apart turns a step), so a step teaches ~30x less.
env_id: ca_env/Locomotion-v1
max_cycles: 100
schedule: spaced
shield: local
