# BenchMARL task ca_env/locomotion: a 10x5 robot walking east on flat ground, under the paper's
# schedule (each module acts on what it sees at its own turn). Every key but env_id is an env
# option of ca_env.make_torchrl (ca_env.envs.config.EnvConfig, plus max_cycles), passed as is.
env_id: ca_env/Locomotion-v1
max_cycles: 200
