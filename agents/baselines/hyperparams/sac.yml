# rl-baselines3-zoo hyperparameters, written by scripts/tune_baselines.py (n_timesteps: the
# comparison's final budget; env_kwargs/env_wrapper: the oracle variant with the task settings)
# SDREPendulum-v0: tuned, best of 11 finished trials of study sac-SDREPendulum-v0-oracle (trial 6, J = 4.0373 after 6000 agent steps)
# SDREVanDerPol-v0: tuned, best of 8 finished trials of study sac-SDREVanDerPol-v0-oracle (trial 5, J = 2.2831 after 6000 agent steps)
SDREPendulum-v0:
  batch_size: 256
  buffer_size: 8000
  ent_coef: auto_0.1
  gamma: 0.9801986733067553
  gradient_steps: 16
  learning_rate: 0.0020168419471267404
  learning_starts: 500
  n_envs: 1
  n_timesteps: 8000
  policy: MlpPolicy
  policy_kwargs:
    net_arch: [400, 300]
  tau: 0.02
  train_freq: 16
  env_kwargs: {max_torque: 15.0, initial_state_cov: 0.25}
  env_wrapper:
  - agents.variants.OracleObservation
  - agents.variants.ActionRepeat: {k: 5}
  - agents.variants.ScaleReward: {scale: 10.0}
  - gymnasium.wrappers.RescaleAction: {min_action: -1.0, max_action: 1.0}
SDREVanDerPol-v0:
  batch_size: 128
  buffer_size: 8000
  ent_coef: auto_0.1
  gamma: 0.9801986733067553
  gradient_steps: 4
  learning_rate: 0.0022063133570007472
  learning_starts: 1000
  n_envs: 1
  n_timesteps: 8000
  policy: MlpPolicy
  policy_kwargs:
    net_arch: [400, 300]
  tau: 0.02
  train_freq: 4
  env_kwargs: {max_action: 8.0, initial_state_cov: 0.25}
  env_wrapper:
  - agents.variants.OracleObservation
  - agents.variants.ActionRepeat: {k: 5}
  - agents.variants.ScaleReward: {scale: 10.0}
  - gymnasium.wrappers.RescaleAction: {min_action: -1.0, max_action: 1.0}
