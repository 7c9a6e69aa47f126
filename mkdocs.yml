site_name: sdre-gym
site_description: Gymnasium environments, state estimators and agents for SDRE control of noisy, partially observed nonlinear systems
site_dir: build/site
docs_dir: docs
strict: true

validation:
  omitted_files: info
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Envs: envs.md
  - Estimators: estimators.md
  - Wrapping any env: wrapping.md
  - Agents and the RL comparison:
      - RL comparison: rl.md
      - Agents and RLlib: rllib.md
  - Robustness: robustness.md
  - Reproducing the paper: reproduce.md
  - Benchmarks: benchmarks.md
  - API reference:
      - sdre_gym.envs: api/envs.md
      - sdre_gym.models: api/models.md
      - sdre_gym.estimators: api/estimators.md
      - sdre_gym.wrappers: api/wrappers.md
      - sdre_gym.vector_wrappers: api/vector_wrappers.md
      - sdre_gym.riccati: api/riccati.md
      - sdre_gym.kernels: api/kernels.md
      - agents: api/agents.md
      - agents.baselines: api/baselines.md
  - Design: design.md

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: sphinx
            show_source: false
            members_order: source
            show_root_heading: true
            show_signature_annotations: true
            separate_signature: true
            filters: ["!^_"]
