# BenchMARL task ca_env/layers: two stacked 10x5 layers on flat ground.
env_id: ca_env/Layers-v1
max_cycles: 200
