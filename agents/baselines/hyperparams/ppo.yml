# rl-baselines3-zoo hyperparameters, written by scripts/tune_baselines.py (n_timesteps: the
# comparison's final budget; env_kwargs/env_wrapper: the oracle variant with the task settings)
# SDREPendulum-v0: tuned, best of 6 finished trials of study ppo-SDREPendulum-v0-oracle (trial 4, J = 428.0648 after 6000 agent steps)
# SDREVanDerPol-v0: transferred from the tuning on SDREPendulum-v0 (study ppo-SDREPendulum-v0-oracle, trial 4); not tuned on SDREVanDerPol-v0
SDREPendulum-v0:
  batch_size: 64
  clip_range: 0.1
  ent_coef: 1.840603941042317e-08
  gae_lambda: 0.95
  gamma: 0.9801986733067553
  learning_rate: 0.0026817625960834104
  n_envs: 4
  n_epochs: 10
  n_steps: 128
  n_timesteps: 15000
  policy: MlpPolicy
  policy_kwargs:
    net_arch: [256, 256]
    log_std_init: -0.15306807965531188
  sde_sample_freq: 4
  use_sde: true
  env_kwargs: {max_torque: 15.0, initial_state_cov: 0.25}
  env_wrapper:
  - agents.variants.OracleObservation
  - agents.variants.ActionRepeat: {k: 5}
  - agents.variants.ScaleReward: {scale: 10.0}
  - gymnasium.wrappers.RescaleAction: {min_action: -1.0, max_action: 1.0}
SDREVanDerPol-v0:
  batch_size: 64
  clip_range: 0.1
  ent_coef: 1.840603941042317e-08
  gae_lambda: 0.95
  gamma: 0.9801986733067553
  learning_rate: 0.0026817625960834104
  n_envs: 4
  n_epochs: 10
  n_steps: 128
  n_timesteps: 15000
  policy: MlpPolicy
  policy_kwargs:
    net_arch: [256, 256]
    log_std_init: -0.15306807965531188
  sde_sample_freq: 4
  use_sde: true
  env_kwargs: {max_action: 8.0, initial_state_cov: 0.25}
  env_wrapper:
  - agents.variants.OracleObservation
  - agents.variants.ActionRepeat: {k: 5}
  - agents.variants.ScaleReward: {scale: 10.0}
  - gymnasium.wrappers.RescaleAction: {min_action: -1.0, max_action: 1.0}
