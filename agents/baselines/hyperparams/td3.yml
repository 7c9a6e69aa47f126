# rl-baselines3-zoo hyperparameters, written by scripts/tune_baselines.py (n_timesteps: the
# comparison's final budget; env_kwargs/env_wrapper: the oracle variant with the task settings)
# SDREPendulum-v0: tuned, best of 10 finished trials of study td3-SDREPendulum-v0-oracle (trial 14, J = 4.0368 after 6000 agent steps)
# SDREVanDerPol-v0: tuned, best of 14 finished trials of study td3-SDREVanDerPol-v0-oracle (trial 2, J = 2.3899 after 6000 agent steps)
SDREPendulum-v0:
  batch_size: 256
  buffer_size: 8000
  gamma: 0.9801986733067553
  gradient_steps: 4
  learning_rate: 0.0015170629803389092
  learning_starts: 500
  n_envs: 1
  n_timesteps: 8000
  noise_std: 0.1775973656748059
  noise_type: normal
  policy: MlpPolicy
  policy_kwargs:
    net_arch: [400, 300]
  tau: 0.02
  train_freq: 4
  env_kwargs: {max_torque: 15.0, initial_state_cov: 0.25}
  env_wrapper:
  - agents.variants.OracleObservation
  - agents.variants.ActionRepeat: {k: 5}
  - agents.variants.ScaleReward: {scale: 10.0}
  - gymnasium.wrappers.RescaleAction: {min_action: -1.0, max_action: 1.0}
SDREVanDerPol-v0:
  batch_size: 128
  buffer_size: 8000
  gamma: 0.9801986733067553
  gradient_steps: 1
  learning_rate: 0.00010659941309425501
  learning_starts: 2000
  n_envs: 1
  n_timesteps: 8000
  noise_std: 0.30658854668804586
  noise_type: normal
  policy: MlpPolicy
  policy_kwargs:
    net_arch: [64, 64]
  tau: 0.01
  train_freq: 1
  env_kwargs: {max_action: 8.0, initial_state_cov: 0.25}
  env_wrapper:
  - agents.variants.OracleObservation
  - agents.variants.ActionRepeat: {k: 5}
  - agents.variants.ScaleReward: {scale: 10.0}
  - gymnasium.wrappers.RescaleAction: {min_action: -1.0, max_action: 1.0}
