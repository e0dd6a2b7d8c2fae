# BenchMARL task ca_env/obstacles: a 10x5 robot that meets a step 3 cells high at x=16.
env_id: ca_env/Obstacles-v1
max_cycles: 200
