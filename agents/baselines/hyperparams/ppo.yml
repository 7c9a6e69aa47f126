# rl-baselines3-zoo hyperparameters, written by scripts/tune_baselines.py (n_timesteps: the
# comparison's final budget; env_kwargs/env_wrapper: the oracle variant with the task settings)
# SDREPendulum-v0: tuned, best of 20 finished trials of study ppo-SDREPendulum-v0-oracle (trial 21, J = 46.4822 after 6000 agent steps)
# SDREVanDerPol-v0: tuned, best of 12 finished trials of study ppo-SDREVanDerPol-v0-oracle (trial 24, J = 2.8952 after 6000 agent steps)
SDREPendulum-v0:
  batch_size: 64
  clip_range: 0.1
  ent_coef: 1.7546423039469945e-08
  gae_lambda: 0.95
  gamma: 0.9801986733067553
  learning_rate: 0.0021813106928280346
  n_envs: 4
  n_epochs: 10
  n_steps: 128
  n_timesteps: 8000
  policy: MlpPolicy
  policy_kwargs:
    net_arch: [256, 256]
    log_std_init: -0.5051301634178766
  sde_sample_freq: 4
  use_sde: true
  env_kwargs: {max_torque: 15.0, initial_state_cov: 0.25}
  env_wrapper:
  - agents.variants.OracleObservation
  - agents.variants.ActionRepeat: {k: 5}
  - agents.variants.ScaleReward: {scale: 10.0}
  - gymnasium.wrappers.RescaleAction: {min_action: -1.0, max_action: 1.0}
SDREVanDerPol-v0:
  batch_size: 256
  clip_range: 0.3
  ent_coef: 3.95462261345666e-08
  gae_lambda: 0.95
  gamma: 0.9801986733067553
  learning_rate: 0.0006944331371221624
  n_envs: 4
  n_epochs: 20
  n_steps: 256
  n_timesteps: 8000
  policy: MlpPolicy
  policy_kwargs:
    net_arch: [64, 64]
    log_std_init: -1.3860871872929503
  sde_sample_freq: 4
  use_sde: true
  env_kwargs: {max_action: 8.0, initial_state_cov: 0.25}
  env_wrapper:
  - agents.variants.OracleObservation
  - agents.variants.ActionRepeat: {k: 5}
  - agents.variants.ScaleReward: {scale: 10.0}
  - gymnasium.wrappers.RescaleAction: {min_action: -1.0, max_action: 1.0}
