# Pixel DeepMind Control (btrl.envs.make_env). Schedules count env steps, action repeat included.
size: 64             # observation (size, size, 3) uint8
action_repeat: 2     # Dreamer's setting on every task
camera: 0
episode_length: 1000 # env steps (= 500 agent steps at action repeat 2)
cache_mb: 512        # decoded background frames kept in RAM per split
