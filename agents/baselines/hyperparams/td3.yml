# rl-baselines3-zoo hyperparameters, written by scripts/tune_baselines.py (n_timesteps: the
# comparison's final budget; env_kwargs/env_wrapper: the oracle variant with the task settings)
# SDREPendulum-v0: tuned, best of 6 finished trials of study td3-SDREPendulum-v0-oracle (trial 5, J = 5.9531 after 6000 agent steps)
# SDREVanDerPol-v0: transferred from the tuning on SDREPendulum-v0 (study td3-SDREPendulum-v0-oracle, trial 5); not tuned on SDREVanDerPol-v0
SDREPendulum-v0:
  batch_size: 256
  buffer_size: 15000
  gamma: 0.9801986733067553
  gradient_steps: 4
  learning_rate: 0.0017996191172800933
  learning_starts: 500
  n_envs: 1
  n_timesteps: 15000
  noise_std: 0.13469348772058182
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
  batch_size: 256
  buffer_size: 15000
  gamma: 0.9801986733067553
  gradient_steps: 4
  learning_rate: 0.0017996191172800933
  learning_starts: 500
  n_envs: 1
  n_timesteps: 15000
  noise_std: 0.13469348772058182
  noise_type: normal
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
