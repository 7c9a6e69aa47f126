# rl-baselines3-zoo hyperparameters, written by scripts/tune_baselines.py (n_timesteps: the
# comparison's final budget; env_kwargs/env_wrapper: the oracle variant with the task settings)
# SDREPendulum-v0: untuned starting point (rl-baselines3-zoo's Pendulum-v1 settings, the task's discount)
# SDREVanDerPol-v0: untuned starting point (rl-baselines3-zoo's Pendulum-v1 settings, the task's discount)
SDREPendulum-v0:
  buffer_size: 15000
  gamma: 0.9801986733067553
  learning_rate: 0.001
  learning_starts: 100
  n_envs: 1
  n_timesteps: 15000
  policy: MlpPolicy
  env_kwargs: {max_torque: 15.0, initial_state_cov: 0.25}
  env_wrapper:
  - agents.variants.OracleObservation
  - agents.variants.ActionRepeat: {k: 5}
  - agents.variants.ScaleReward: {scale: 10.0}
  - gymnasium.wrappers.RescaleAction: {min_action: -1.0, max_action: 1.0}
SDREVanDerPol-v0:
  buffer_size: 15000
  gamma: 0.9801986733067553
  learning_rate: 0.001
  learning_starts: 100
  n_envs: 1
  n_timesteps: 15000
  policy: MlpPolicy
  env_kwargs: {max_action: 8.0, initial_state_cov: 0.25}
  env_wrapper:
  - agents.variants.OracleObservation
  - agents.variants.ActionRepeat: {k: 5}
  - agents.variants.ScaleReward: {scale: 10.0}
  - gymnasium.wrappers.RescaleAction: {min_action: -1.0, max_action: 1.0}
